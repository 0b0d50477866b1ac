"""`posebert-jax refine` on files: read a motion file (.npz rotations / axis-angle / keypoints,
or .bvh), run `inference.refine`'s pipeline, write the same format (see `inference.refine` for
the inputs, the outputs and the pipeline). Never writes over the input, refuses an existing
output without --force, writes atomically; errors name the file and the problem.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from posebert_jax.common.files import atomic_write
from posebert_jax.evaluation.trained import skeleton_differences
from posebert_jax.inference.refine import (RefineError, RefineModel, RefineOptions, _timed_windows,
                                           gap_structure, load_refine_model, refine_rotmats)
from posebert_jax.inference.validity import ROTATION_TOL, orthonormality_error, rotation_frames_valid

__all__ = ["refine_file", "add_refine_arguments", "run_cli"]


# ------------------------------------------------------------------------------ file reading
def _real(path, key: str, a) -> np.ndarray:
    """`a` as an array of real numbers; complex, string or object arrays are refused."""
    a = np.asarray(a)
    if a.dtype.kind not in "biuf":
        raise RefineError(path, f"{key} must hold real numbers, got dtype {a.dtype}")
    return a


def _frame_visibility(path, arrays: list[np.ndarray], mask, F: int) -> np.ndarray:
    finite = np.ones(F, bool)
    for a in arrays:
        finite &= np.all(np.isfinite(a.reshape(F, -1)), axis=1)
    if mask is not None:
        m = np.asarray(mask)
        if m.shape != (F,):
            raise RefineError(path, f"mask must be (F,) = ({F},), got {m.shape}")
        if m.dtype.kind not in "biuf":
            raise RefineError(path, f"mask must be numbers (1 observed, 0 missing), got dtype "
                                    f"{m.dtype}")
        if m.dtype != bool and not np.all(np.isin(m[np.isfinite(m)], (0, 1))):
            raise RefineError(path, "mask must hold only 0 and 1 (1 = observed)")
        finite &= np.nan_to_num(m.astype(np.float64), nan=0.0) > 0.5
    if not finite.any():
        raise RefineError(path, f"all {F} frames are missing (mask 0 or NaN): nothing to refine")
    return finite


def _check_rotations(path, R: np.ndarray, visible: np.ndarray, key: str) -> None:
    Rv = R[visible].astype(np.float64)
    if len(Rv) and rotation_frames_valid(Rv).all():
        return
    err = orthonormality_error(Rv).max() if len(Rv) else 0.0
    det = np.linalg.det(Rv) if len(Rv) else np.ones(1)
    if not err <= ROTATION_TOL or np.any(det <= 0):
        raise RefineError(path, f"{key} are not rotation matrices (max |R^T R - I| = {err:.3g}, "
                                f"min det = {det.min():.3g})")


def _interp_linear(x: np.ndarray, visible: np.ndarray) -> np.ndarray:
    """(F, ...) with missing frames linearly interpolated per entry (held beyond the ends)."""
    F = len(x)
    t = np.arange(F)
    flat = x.reshape(F, -1).astype(np.float64)
    out = np.stack([np.interp(t, t[visible], flat[visible, k]) for k in range(flat.shape[1])], 1)
    return out.reshape(x.shape).astype(x.dtype)


def _open_npz(path) -> dict:
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except (ValueError, OSError, EOFError) as e:
        raise RefineError(path, f"not a readable .npz motion file ({e})") from None


def _need_skeleton(model: RefineModel, path, what: str):
    if model.skeleton is None:
        raise RefineError(path, f"{what} needs the model's skeleton, which {model.source} does "
                                "not provide (its data store is gone?)")
    return model.skeleton


def _refine_npz_rotations(model, path, arrays, options):
    J = model.num_joints
    if "rotmats" in arrays:
        key, R = "rotmats", _real(path, "rotmats", arrays["rotmats"])
        if R.ndim != 4 or R.shape[1:] != (J, 3, 3):
            raise RefineError(path, f"rotmats must be (F, {J}, 3, 3) for this model "
                                    f"({J} joints), got {R.shape}")
    elif "poses" in arrays:
        key, P = "poses", _real(path, "poses", arrays["poses"])
        if P.ndim != 2 or P.shape[1] != 3 * J:
            raise RefineError(path, f"poses must be (F, {3 * J}) axis-angle for this model "
                                    f"({J} joints), got {P.shape}")
        R = np.full(P.shape[:1] + (J, 3, 3), np.nan)
        ok = np.all(np.isfinite(P), axis=1)
        R[ok] = Rotation.from_rotvec(P[ok].reshape(-1, 3)).as_matrix().reshape(-1, J, 3, 3)
    else:
        raise RefineError(path, f"no motion: expected 'rotmats' (F, J, 3, 3) or 'poses' (F, 3J) "
                                f"for a rotation model, found keys {sorted(arrays)}")
    F = len(R)
    if F == 0:
        raise RefineError(path, f"{key} has 0 frames")
    extra = [_real(path, "trans", arrays["trans"])] if "trans" in arrays else []
    if extra and extra[0].shape != (F, 3):
        raise RefineError(path, f"trans must be (F, 3) = ({F}, 3), got {extra[0].shape}")
    visible = _frame_visibility(path, [R] + extra, arrays.get("mask"), F)
    _check_rotations(path, R, visible, key)
    refined, info = refine_rotmats(model, R.astype(np.float32), visible, options)
    out = dict(arrays)
    if key == "rotmats":
        out["rotmats"] = refined.astype(R.dtype if R.dtype.kind == "f" else np.float32)
    else:
        rv = Rotation.from_matrix(refined.reshape(-1, 3, 3).astype(np.float64)).as_rotvec()
        out["poses"] = rv.reshape(F, 3 * J).astype(arrays["poses"].dtype if
                                                   arrays["poses"].dtype.kind == "f" else np.float32)
    if extra:
        out["trans"] = _interp_linear(extra[0], visible)
    out["mask"] = (np.asarray(arrays["mask"]) if "mask" in arrays else np.ones(F, np.float32))
    return out, info


def _refine_npz_keypoints(model, path, arrays, options):
    from posebert_jax.data import representations as rep
    from posebert_jax.maths.np_rotations import forward_kinematics
    skel = _need_skeleton(model, path, "a keypoint model")
    K = skel.num_joints
    if "joints3d" not in arrays:
        raise RefineError(path, f"a {model.representation} model reads 'joints3d' (F, {K}, 3); "
                                f"found keys {sorted(arrays)}")
    P = _real(path, "joints3d", arrays["joints3d"]).astype(np.float64)
    if P.ndim != 3 or P.shape[1:] != (K, 3):
        raise RefineError(path, f"joints3d must be (F, {K}, 3) for this model, got {P.shape}")
    F = len(P)
    if F == 0:
        raise RefineError(path, "joints3d has 0 frames")
    with_2d = model.representation == "keypoints3d+2d"
    checked = [P]
    if with_2d and "joints2d" in arrays:
        P2 = _real(path, "joints2d", arrays["joints2d"]).astype(np.float64)
        if P2.shape != (F, K, 2):
            raise RefineError(path, f"joints2d must be (F, {K}, 2), got {P2.shape}")
        checked.append(P2)
    visible = _frame_visibility(path, checked, arrays.get("mask"), F)
    _, _, gap_len, _ = gap_structure(visible)
    long = gap_len > (options.long_gap if options.long_gap is not None else model.window // 2)
    Pf = _interp_linear(P, visible)
    seen = visible | long
    lengths = rep.bone_lengths(np.asarray(skel.offsets, np.float64))
    x = rep.keypoints_to_input(Pf, skel.parents, lengths, rep.canonical_spec(skel.names))
    if with_2d:
        dc = model.data_cfg
        P2 = (_interp_linear(checked[1], visible) if len(checked) > 1 else
              rep.project_to_2d(Pf, dc.focal, dc.image_size))
        x = np.concatenate([x, P2.reshape(F, 2 * K)], -1)
    x = (x * seen[:, None]).astype(np.float32)
    res, cost = _timed_windows(model, x, seen.astype(np.float32), options.batch_size)
    R = np.asarray(res["rotmats"], np.float32)
    # FK with the input's own bone scale, placed at the input's root position.
    in_len = np.linalg.norm(Pf[:, 1:] - Pf[:, [max(p, 0) for p in skel.parents[1:]]], axis=-1)
    scale = float(np.median(in_len[visible].mean(0) / np.maximum(lengths[1:], 1e-9)))
    offsets = np.asarray(skel.offsets, np.float64) * scale
    root = Pf[:, 0] - offsets[0]
    joints = forward_kinematics(R, offsets.astype(np.float32), skel.parents,
                                root.astype(np.float32))[1]
    out = dict(arrays)
    out["rotmats"] = R
    out["joints3d"] = np.asarray(joints, np.float32)
    if with_2d and "joints2d" in arrays:
        out["joints2d"] = rep.project_to_2d(out["joints3d"], model.data_cfg.focal,
                                            model.data_cfg.image_size).astype(np.float32)
    if "transl_params" in res:
        from posebert_jax.data.representations import translation_from_target
        out["transl"] = translation_from_target(np.asarray(res["transl_params"]),
                                                model.data_cfg.focal,
                                                model.data_cfg.image_size).astype(np.float32)
    out["mask"] = np.asarray(arrays["mask"]) if "mask" in arrays else np.ones(F, np.float32)
    info = {"frames": F, "observed": int(visible.sum()), "outliers": 0,
            "long_gap_frames": int(long.sum()), **cost}
    return out, info


def _refine_bvh(model, path, options) -> dict:
    from posebert_jax.formats.bvh import load_bvh
    from posebert_jax.formats.motion import MocapFormatError
    if model.representation != "rotations":
        raise RefineError(path, f"a .bvh input needs a rotation model, this one reads "
                                f"{model.representation}")
    try:
        skel, motion = load_bvh(path)
    except MocapFormatError as e:
        raise RefineError(path, f"not a readable BVH file ({e.problem})") from None
    if skel.num_joints != model.num_joints:
        raise RefineError(path, f"{skel.num_joints} joints, the model expects {model.num_joints}")
    ms = _need_skeleton(model, path, "a .bvh input (its hierarchy is compared with the model's)")
    diff = skeleton_differences(ms, skel, offsets=False)   # bone lengths may differ: the actor
    if diff:
        raise RefineError(path, f"hierarchy differs from the skeleton of {model.source}: "
                                + "; ".join(diff))
    R, tr = motion.rotmats, motion.root_translation
    visible = _frame_visibility(path, [R, tr], None, len(R))
    refined, info = refine_rotmats(model, R, visible, options)
    return {"bvh": (refined, _interp_linear(tr, visible))}, info


# ------------------------------------------------------------------------------ the command
def _write_npz(out: Path, arrays: dict) -> None:
    """An uncompressed .npz as np.load reads it, written member by member so that every key
    round-trips (np.savez takes keys such as `file` or `allow_pickle` as its own arguments)."""
    import zipfile

    def write(tmp):
        with zipfile.ZipFile(tmp, "w", zipfile.ZIP_STORED, allowZip64=True) as zf:
            for key, value in arrays.items():
                with zf.open(f"{key}.npy", "w", force_zip64=True) as member:
                    np.lib.format.write_array(member, np.asanyarray(value), allow_pickle=False)
    atomic_write(out, write)


def refine_file(model_spec, input_path, out_path, *, force: bool = False,
                options: RefineOptions = RefineOptions(), model: RefineModel | None = None) -> dict:
    """Refines `input_path` into `out_path` (see the module docstring); returns the info dict.

    Never writes over the input; refuses an existing output unless `force`; on any error
    nothing is written (the output appears in one rename).
    """
    inp, out = Path(input_path), Path(out_path)
    if not inp.is_file():
        raise RefineError(inp, "no such input file")
    if out.exists() and out.resolve() == inp.resolve():
        raise RefineError(out, "the output would overwrite the input; choose another --out")
    if out.exists() and not force:
        raise RefineError(out, "exists; pass --force to overwrite it")
    if not out.parent.is_dir():
        raise RefineError(out, f"output folder {out.parent} does not exist")
    suffix = inp.suffix.lower()
    if suffix not in (".npz", ".bvh"):
        raise RefineError(inp, "not a motion file: expected .npz or .bvh")
    if out.suffix.lower() != suffix:
        raise RefineError(out, f"the output must be a {suffix} like the input")
    model = model or load_refine_model(model_spec)
    if suffix == ".bvh":
        from posebert_jax.formats.bvh_writer import write_bvh_like
        res, info = _refine_bvh(model, inp, options)
        refined, tr = res["bvh"]
        write_bvh_like(inp, out, refined, tr)
    else:
        arrays = _open_npz(inp)
        if model.representation == "rotations":
            res, info = _refine_npz_rotations(model, inp, arrays, options)
        else:
            res, info = _refine_npz_keypoints(model, inp, arrays, options)
        _write_npz(out, res)
    info["output"] = str(out)
    return info


def add_refine_arguments(p) -> None:
    p.add_argument("--model", required=True, help="a training work dir (its best checkpoint) or "
                                                  "an exported weights .npz")
    p.add_argument("--input", required=True, help=".npz (rotmats | poses | joints3d, optional "
                                                  "trans, mask) or .bvh")
    p.add_argument("--out", required=True, help="output file, same format as the input")
    p.add_argument("--force", action="store_true", help="overwrite an existing --out")
    p.add_argument("--no-outliers", action="store_true",
                   help="do not treat outlier frames as missing")
    p.add_argument("--no-noise-fallback", action="store_true",
                   help="use the model output alone (no Savitzky-Golay combination by the "
                        "estimated noise level)")


def run_cli(args) -> int:
    """The body of `posebert-jax refine`: one line of summary, exit 2 with one line on bad input."""
    import sys
    opts = RefineOptions(reject_outliers=not args.no_outliers,
                         noise_fallback=not args.no_noise_fallback)
    try:
        info = refine_file(args.model, args.input, args.out, force=args.force, options=opts)
    except RefineError as e:
        print(f"posebert-jax refine: error: {e}", file=sys.stderr)
        return 2
    noise = info.get("noise_estimate_rad")
    print(f"refined {info['frames']} frames ({info['observed']} observed, {info['outliers']} "
          f"outliers dropped, {info['long_gap_frames']} in long gaps"
          + (f", noise ~{noise:.3f} rad" if noise is not None else "")
          + f"); model {info['model_seconds']:.2f}s = {info['ms_per_frame']:.2f} ms/frame with "
          f"XLA compilation, {info['warm_ms_per_frame']:.3f} ms/frame warm; wrote {info['output']}")
    return 0
