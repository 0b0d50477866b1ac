"""reports.write_report's animation and the in-betweening table's two quaternion conventions."""
import json

import numpy as np
import pytest
from motion_fixtures import TINY_SKELETON, smooth_motion
from PIL import Image

from posebert_jax.evaluation import animation, inbetween, reports, tasks


def _results(with_animation: bool):
    rng = np.random.default_rng(1)
    rot, root = smooth_motion(rng, 150, TINY_SKELETON.num_joints, speed=0.1)
    train = [smooth_motion(rng, 120, TINY_SKELETON.num_joints, speed=0.1) for _ in range(2)]
    ib = inbetween.inbetween([rot], [root], [a for a, _ in train], [b for _, b in train],
                             TINY_SKELETON, None, lengths=(5, 15))
    plot = tasks.per_frame_example(rot, root, TINY_SKELETON, None, frames=60)
    if with_animation:
        plot["animation"] = animation.task_clips(rot, root, TINY_SKELETON, None, seconds=0.5,
                                                 fps=30.0)
    return {"split": "test", "num_frames": 150, "model": None, "inbetween": ib["rows"],
            "inbetween_info": {k: v for k, v in ib.items() if k != "rows"}, "_plot": plot}


def test_write_report_writes_the_animation_of_both_tasks(tmp_path):
    md = reports.write_report(_results(True), tmp_path / "rep")
    gif = tmp_path / "rep" / "animation.gif"
    im = Image.open(gif)
    assert im.n_frames == 15                                       # 0.5 s at 30 fps
    data = json.loads((tmp_path / "rep" / "report.json").read_text())
    assert data["animation"]["frames"] == 15 and tuple(data["animation"]["size"]) == im.size
    assert "![animation](animation.gif)" in md.read_text()
    # frames differ (the skeletons move), and a second write refuses to replace the animation
    im.seek(0)
    a = np.asarray(im.convert("RGB"), np.int16)
    im.seek(14)
    b = np.asarray(im.convert("RGB"), np.int16)
    assert (np.abs(a - b).max(-1) > 100).sum() > 20
    with pytest.raises(FileExistsError, match="animation.gif"):
        reports.write_report(_results(True), tmp_path / "rep")


def test_write_report_without_material_writes_no_animation(tmp_path):
    md = reports.write_report(_results(False), tmp_path / "rep")
    assert not (tmp_path / "rep" / "animation.gif").exists()
    assert "animation" not in md.read_text().lower().split("## in-betweening")[0]
    assert "animation" not in json.loads((tmp_path / "rep" / "report.json").read_text())


def test_inbetween_table_shows_released_and_aligned_quaternion_scores():
    rows = [{"length": 5, "interp": {"l2q": 0.5, "l2p": 0.3, "npss": 0.01, "mpjpe": 20.0,
                                     "l2q_aligned": 0.25, "npss_aligned": 0.005},
             "zero_vel": None, "posebert": None}]
    table = reports.inbetween_table(rows)
    head, _, *body = table.splitlines()
    cols = [c.strip() for c in head.strip("|").split("|")]
    assert cols == ["method", "L2Q 5", "L2P 5", "NPSS 5", "MPJPE 5 (mm)", "L2Q 5 aligned",
                    "NPSS 5 aligned"]
    interp = next(r for r in body if r.startswith("| Interpolation |"))
    cells = [c.strip() for c in interp.strip("|").split("|")]
    assert cells[1:] == ["0.50", "0.30", "0.0100", "20.0", "0.25", "0.0050"]
    # the published rows put their L2P under the L2P column only
    pub = next(r for r in body if r.startswith("| Interpolation (published"))
    assert [c.strip() for c in pub.strip("|").split("|")][1:] == ["", "0.37", "", "", "", ""]
