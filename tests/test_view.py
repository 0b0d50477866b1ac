"""`posebert-jax view` and the reports' animation, tested on the files they write."""
import numpy as np
import pytest
from motion_fixtures import TINY_SKELETON, smooth_motion
from PIL import Image

from posebert_jax.cli import main
from posebert_jax.evaluation import animation
from posebert_jax.maths.np_rotations import forward_kinematics

BVH = """HIERARCHY
ROOT Hips
{
  OFFSET 0.0 0.0 0.0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT Spine
  {
    OFFSET 0.0 30.0 0.0
    CHANNELS 3 Zrotation Xrotation Yrotation
    JOINT Head
    {
      OFFSET 0.0 20.0 0.0
      CHANNELS 3 Zrotation Xrotation Yrotation
      End Site
      {
        OFFSET 0.0 10.0 0.0
      }
    }
  }
}
MOTION
Frames: {n}
Frame Time: 0.0333333
{rows}
"""


def _frames(path):
    im = Image.open(path)
    out = []
    for i in range(im.n_frames):
        im.seek(i)
        out.append(np.asarray(im.convert("RGB"), np.int16))
    return out


def _moving_joints(n=24, seed=0):
    rot, root = smooth_motion(np.random.default_rng(seed), n, TINY_SKELETON.num_joints, speed=0.2)
    _, P = forward_kinematics(rot.astype(np.float64), TINY_SKELETON.offsets, TINY_SKELETON.parents, root)
    return rot, root, P


def _write_bvh(path, n=20):
    t = np.arange(n)
    rows = [f"{0.5 * i} 90.0 0.0 {40 * np.sin(i / 3)} 0.0 0.0 {30 * np.cos(i / 4)} 10.0 0.0 "
            f"{20 * np.sin(i / 2)} 0.0 0.0" for i in t]
    path.write_text(BVH.replace("{n}", str(n)).replace("{rows}", "\n".join(rows)))
    return path


def test_view_npz_joints3d_frame_count_size_and_motion(tmp_path):
    _, _, P = _moving_joints(24)
    np.savez(tmp_path / "clip.npz", joints3d=P, parents=np.array(TINY_SKELETON.parents))
    out = tmp_path / "clip.gif"
    assert main(["view", str(tmp_path / "clip.npz"), "--out", str(out)]) == 0
    frames = _frames(out)
    assert len(frames) == 24
    im = Image.open(out)
    assert im.size == (frames[0].shape[1], frames[0].shape[0]) and min(im.size) > 100
    # the skeleton moves: consecutive frames differ in pixels
    diffs = [np.abs(a - b).sum() for a, b in zip(frames, frames[1:])]
    assert min(diffs) > 0


def test_view_frames_range_and_fps(tmp_path):
    _, _, P = _moving_joints(30)
    np.savez(tmp_path / "clip.npz", joints3d=P)
    out = tmp_path / "part.gif"
    assert main(["view", str(tmp_path / "clip.npz"), "--out", str(out), "--frames", "5:17",
                 "--fps", "10"]) == 0
    im = Image.open(out)
    assert im.n_frames == 12
    assert im.info["duration"] == 100


def test_view_beside_gives_two_panels(tmp_path):
    rot, root, P = _moving_joints(16)
    sk = TINY_SKELETON
    # a rotations file with its skeleton, and a still copy of it beside
    np.savez(tmp_path / "a.npz", rotmats=rot, trans=root, parents=np.array(sk.parents), offsets=sk.offsets)
    still = np.repeat(P[:1], 16, axis=0)
    np.savez(tmp_path / "b.npz", joints3d=still, parents=np.array(sk.parents))
    one, two = tmp_path / "one.gif", tmp_path / "two.gif"
    assert main(["view", str(tmp_path / "a.npz"), "--out", str(one)]) == 0
    assert main(["view", str(tmp_path / "a.npz"), "--beside", str(tmp_path / "b.npz"),
                 "--out", str(two)]) == 0
    w1, h1 = Image.open(one).size
    w2, h2 = Image.open(two).size
    assert h2 == h1 and w2 == 2 * w1
    f = _frames(two)
    left = [x[:, : w2 // 2] for x in f]
    right = [x[:, w2 // 2:] for x in f]
    # both halves hold a drawing; the left one (the moving clip) moves, the right (still) one
    # not (pixels that changed a lot: the GIF's per-frame palettes shift anti-aliased edges a bit)
    assert all((x < 128).any() for x in left) and all((x < 128).any() for x in right)

    def changed(a, b):
        return int((np.abs(a - b).max(-1) > 100).sum())
    assert changed(left[0], left[-1]) > 20
    assert changed(right[0], right[-1]) == 0


def test_view_bvh(tmp_path):
    bvh = _write_bvh(tmp_path / "take.bvh", 20)
    out = tmp_path / "take.gif"
    assert main(["view", str(bvh), "--out", str(out)]) == 0
    f = _frames(out)
    assert len(f) == 20 and np.abs(f[0] - f[10]).sum() > 0


def test_view_rotations_with_a_bvh_skeleton(tmp_path):
    bvh = _write_bvh(tmp_path / "take.bvh", 12)
    from posebert_jax.formats.bvh import load_bvh
    sk, motion = load_bvh(bvh, to_metres=True)
    np.savez(tmp_path / "r.npz", rotmats=motion.rotmats)
    out = tmp_path / "r.gif"
    assert main(["view", str(tmp_path / "r.npz"), "--out", str(out), "--skeleton", str(bvh)]) == 0
    assert Image.open(out).n_frames == 12


@pytest.mark.parametrize("case", ["garbage_npz", "no_motion", "no_skeleton", "bad_bvh", "suffix",
                                  "missing", "nan_only"])
def test_view_refuses_unreadable_inputs_naming_the_file(tmp_path, capsys, case):
    p = tmp_path / {"bad_bvh": "x.bvh", "suffix": "x.txt"}.get(case, "x.npz")
    if case == "garbage_npz":
        p.write_bytes(b"not a zip")
    elif case == "no_motion":
        np.savez(p, foo=np.zeros(3))
    elif case == "no_skeleton":
        np.savez(p, rotmats=np.broadcast_to(np.eye(3), (5, 4, 3, 3)))
    elif case == "bad_bvh":
        p.write_text("HIERARCHY\nROOT Hips\n{\n")
    elif case == "suffix":
        p.write_text("hello")
    elif case == "nan_only":
        np.savez(p, joints3d=np.full((4, 3, 3), np.nan))
    out = tmp_path / "o.gif"
    assert main(["view", str(p), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert str(p) in err and "error" in err
    assert not out.exists()


def test_view_refuses_a_bad_output_before_drawing(tmp_path, capsys):
    _, _, P = _moving_joints(8)
    np.savez(tmp_path / "c.npz", joints3d=P)
    for out in (tmp_path / "missing" / "c.gif", tmp_path / "c.png"):
        assert main(["view", str(tmp_path / "c.npz"), "--out", str(out)]) == 2
        assert str(out) in capsys.readouterr().err and not out.exists()


def test_view_keeps_an_existing_output_unless_forced(tmp_path, capsys):
    _, _, P = _moving_joints(8)
    np.savez(tmp_path / "c.npz", joints3d=P)
    out = tmp_path / "c.gif"
    out.write_bytes(b"mine")
    assert main(["view", str(tmp_path / "c.npz"), "--out", str(out)]) == 2
    assert out.read_bytes() == b"mine" and "--force" in capsys.readouterr().err
    assert main(["view", str(tmp_path / "c.npz"), "--out", str(out), "--force"]) == 0
    assert Image.open(out).n_frames == 8


def test_task_clips_animation_has_both_tasks_and_four_methods(tmp_path):
    import jax.numpy as jnp
    rot, root = smooth_motion(np.random.default_rng(3), 40, TINY_SKELETON.num_joints, speed=0.2)
    J = TINY_SKELETON.num_joints

    def rest_pose_model(inputs, mask):    # a "model" that always answers the rest pose
        B, T = mask.shape
        r = np.broadcast_to(np.eye(3, dtype=np.float32), (B, T, J, 3, 3))
        six = np.concatenate([r[..., :, 0], r[..., :, 1]], -1).reshape(B, T, -1)
        return {"rotmats": jnp.asarray(r), "sixd": jnp.asarray(six)}

    clips = animation.task_clips(rot, root, TINY_SKELETON, predict_fn=rest_pose_model, window=16,
                                 seconds=1.0, fps=20.0)
    assert list(clips["rows"]) == ["denoise", "fill"]
    for by_method in clips["rows"].values():
        assert list(by_method) == ["gt", "input", "savgol", "posebert"]
        assert all(v.shape == (20, J, 3) for v in by_method.values())
        np.testing.assert_allclose(by_method["posebert"], by_method["posebert"][:1].repeat(20, 0))
    # the fill task's input holds dropped frames (nearest visible frame): it differs from the truth
    assert np.abs(clips["rows"]["fill"]["input"] - clips["rows"]["fill"]["gt"]).max() > 1e-4
    info = animation.render_task_clips(clips, tmp_path / "anim.gif")
    im = Image.open(tmp_path / "anim.gif")
    assert im.n_frames == info["frames"] == 20 and im.size == tuple(info["size"])
    w, h = im.size
    assert w > 1.5 * h          # a grid of 2 rows x 4 columns


def test_render_refuses_bad_panels_and_suffixes(tmp_path):
    P = np.zeros((3, 2, 3))
    with pytest.raises(ValueError, match="positions"):
        animation.Panel("x", np.zeros((3, 2)), (-1, 0))
    with pytest.raises(ValueError, match="parents"):
        animation.Panel("x", P, (-1,))
    with pytest.raises(ValueError, match=r"\.gif or \.mp4"):
        animation.render([[animation.Panel("x", P, (-1, 0))]], tmp_path / "a.png")


def test_demo_animation_and_its_example_files_view(tmp_path):
    import jax.numpy as jnp
    from posebert_jax.demo import write_demo_animation
    rot, _ = smooth_motion(np.random.default_rng(4), 40, TINY_SKELETON.num_joints, speed=0.2)
    J = TINY_SKELETON.num_joints

    def rest_pose_model(inputs, mask):
        B, T = mask.shape
        r = np.broadcast_to(np.eye(3, dtype=np.float32), (B, T, J, 3, 3))
        six = np.concatenate([r[..., :, 0], r[..., :, 1]], -1).reshape(B, T, -1)
        return {"rotmats": jnp.asarray(r), "sixd": jnp.asarray(six)}

    info = write_demo_animation(tmp_path, rot, TINY_SKELETON, predict_fn=rest_pose_model,
                                window=16, seconds=1.0, fps=25.0)
    assert Image.open(tmp_path / "animation.gif").n_frames == info["frames"] == 25
    with np.load(tmp_path / "example_posebert.npz") as z:
        assert z["joints3d"].shape == (25, J, 3) and list(z["parents"]) == list(TINY_SKELETON.parents)
    out = tmp_path / "clip.gif"
    assert main(["view", str(tmp_path / "example_posebert.npz"), "--beside",
                 str(tmp_path / "example_input.npz"), "--out", str(out)]) == 0
    im = Image.open(out)
    assert im.n_frames == 25 and im.info["duration"] == 40
