"""The `export` and `import-official` commands: a trained run to a weights file, in any format.

    posebert-jax export WORKDIR_OR_CHECKPOINT --out weights.npz [--step N] [--format F]

Formats: `npz` (default), `safetensors` (both `posebert_jax.inference.weights`, which documents
the file's arrays and config), `onnx` (`posebert_jax.inference.onnx_export`) and `official-pt`
(the official PyTorch demo's state dict, `posebert_jax.inference.official`). The export
contract's names (`ExportError`, `make_export`, `read_export`, `load_model`, ...) are offered
here too, so one import serves a user of the weights files.
"""
from __future__ import annotations

from pathlib import Path

from posebert_jax.inference.official import import_official, write_official
from posebert_jax.inference.onnx_export import export_onnx
from posebert_jax.inference.weights import (FORMAT, VERSION, ExportError, check_export,
                                            expected_shapes, load_export, load_model,
                                            make_export, max_relative_error, model_from_export,
                                            param_arrays, read_export, write_export, write_output)

__all__ = ["ExportError", "FORMAT", "VERSION", "FORMATS", "param_arrays", "expected_shapes",
           "make_export", "check_export", "write_export", "write_output", "read_export",
           "load_model", "load_export", "model_from_export", "max_relative_error", "load_run",
           "run_metadata", "export_run"]

FORMATS = ("npz", "safetensors", "onnx", "official-pt")


# ---------------------------------------------------------------------------- training runs
def _resolve_source(src: Path, step: int | None) -> tuple[Path, int | None, bool | None]:
    """(workdir, step, best) of a work dir or one of its checkpoint folders."""
    if src.name.isdigit() and src.parent.name in ("best", "checkpoints"):
        if step is not None and step != int(src.name):
            raise ExportError(f"{src}: --step {step} disagrees with the checkpoint folder given")
        return src.parent.parent, int(src.name), src.parent.name == "best"
    return src, step, None


def load_run(src, *, step: int | None = None):
    """(model, run Config, source dict) of a work dir (its best checkpoint by default, else the
    newest) or of one checkpoint folder (`<workdir>/checkpoints/<step>`, `<workdir>/best/<step>`),
    or of `step` (looked up in checkpoints/, then best/). Checkpoints are verified by the reader.
    """
    from posebert_jax.training.checkpoint import CheckpointError, RunCheckpointer
    from posebert_jax.config.loading import load_config
    from posebert_jax.training.train import Trainer
    src = Path(src)
    if not src.exists():
        raise FileNotFoundError(f"{src}: no such work dir or checkpoint folder")
    workdir, step, best = _resolve_source(src, step)
    if not (workdir / "config.json").is_file():
        raise ExportError(f"{src}: not a posebert-jax work dir or checkpoint folder (no "
                          f"{workdir / 'config.json'})")
    cfg = load_config(str(workdir / "config.json"))
    trainer = Trainer(cfg, cfg.model)
    like = trainer.checkpoint_tree(trainer.init_state())
    ck = RunCheckpointer(workdir, read_only=True)
    # No config comparison: exporting needs the parameter shapes (checked by the restore), not a
    # config the current code could resume with. The reader verifies the checksums.
    if step is None:
        best = bool(ck.steps(best=True))
        if not best and not ck.steps():
            raise CheckpointError(f"{workdir}: no checkpoint saved yet")
        restored, _ = ck.restore_newest(like, best=best)
    else:
        if best is None:
            if step in ck.steps():
                best = False
            elif step in ck.steps(best=True):
                best = True
            else:
                raise CheckpointError(f"{workdir}: no checkpoint of step {step} (checkpoints/: "
                                      f"{ck.steps()}, best/: {ck.steps(best=True)})")
        restored = ck.restore(like, step=step, best=best)
    source = {"workdir": str(workdir.absolute()), "checkpoint": "best" if best else "checkpoints",
              "step": int(restored.step)}
    return trainer.model(restored.state["params"]), cfg, source


def run_metadata(cfg, source: dict | None = None) -> dict:
    """make_export keyword arguments from a run Config: window, representation, skeleton, camera."""
    import logging
    skeleton = None
    try:
        from posebert_jax.data.store import MotionStore
        skeleton = MotionStore.open(cfg.data.store).skeleton
    except Exception as e:  # the store may have moved: export anyway, say so
        logging.getLogger(__name__).warning(
            "store %s unreadable (%s): exporting without the skeleton", cfg.data.store, e)
    camera = ({"focal": float(cfg.data.focal), "image_size": list(cfg.data.image_size)}
              if cfg.model.predict_translation or cfg.data.use_camera else None)
    return dict(window=cfg.data.window, representation=cfg.data.representation,
                skeleton=skeleton, camera=camera, source=source)


def export_run(src, out, *, step: int | None = None, fmt: str = "npz", force: bool = False,
               **fmt_options) -> Path:
    """Exports a trained run (see `load_run`) to `out` in `fmt` (one of FORMATS)."""
    if fmt not in FORMATS:
        raise ExportError(f"unknown export format {fmt!r}; known: {', '.join(FORMATS)}")
    out = Path(out)
    if out.exists() and not force:  # before the (slow) restore
        raise ExportError(f"{out}: already exists (pass --force to overwrite)")
    model, cfg, source = load_run(src, step=step)
    meta = run_metadata(cfg, source)
    if fmt == "official-pt":
        return write_official(model, out, force=force)
    if fmt == "onnx":
        return export_onnx(model, out, window=cfg.data.window, force=force, **fmt_options)
    arrays, config = make_export(model, **meta)
    return write_export(out, arrays, config, fmt=fmt, force=force)


# ---------------------------------------------------------------------------- CLI bodies
def add_export_arguments(p) -> None:
    p.add_argument("source", metavar="WORKDIR_OR_CHECKPOINT",
                   help="a training work dir (its best checkpoint, else the newest) or one "
                        "checkpoint folder (<workdir>/checkpoints/<step> or <workdir>/best/<step>)")
    p.add_argument("--out", required=True, help="output file")
    p.add_argument("--step", type=int, default=None,
                   help="export this step's checkpoint instead of the best one")
    p.add_argument("--format", dest="fmt", choices=FORMATS, default=None,
                   help="npz (default; float32 arrays + config_json), safetensors (same tensors, "
                        "JSON in its metadata), onnx (inference graph, needs the onnx extra), "
                        "official-pt (the official PyTorch demo's state dict, needs torch); "
                        "default: from the --out suffix, else npz")
    p.add_argument("--force", action="store_true", help="overwrite an existing --out")


def _format_from_suffix(out: str) -> str:
    suffix = Path(out).suffix.lower()
    return {".safetensors": "safetensors", ".onnx": "onnx", ".pt": "official-pt",
            ".pth": "official-pt"}.get(suffix, "npz")


def run_export_cli(args) -> int:
    fmt = args.fmt or _format_from_suffix(args.out)
    path = export_run(args.source, args.out, step=args.step, fmt=fmt, force=args.force)
    print(f"wrote {path} ({fmt}, {path.stat().st_size / 1e6:.2f} MB)")
    return 0


def add_import_arguments(p) -> None:
    p.add_argument("checkpoint", metavar="FILE.pt",
                   help="an official PoseBERT checkpoint ({'model_state_dict': ...}) or a bare "
                        "state dict in that layout")
    p.add_argument("--out", required=True, help="output weights file (.npz or .safetensors)")
    p.add_argument("--heads", type=int, default=8,
                   help="attention heads of that model (not stored in a state dict; official "
                        "default %(default)s)")
    p.add_argument("--force", action="store_true", help="overwrite an existing --out")


def run_import_cli(args) -> int:
    path = import_official(args.checkpoint, args.out, heads=args.heads, force=args.force)
    print(f"wrote {path}")
    return 0
