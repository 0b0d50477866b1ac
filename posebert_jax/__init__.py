"""posebert-jax: PoseBERT (Baradel et al., TPAMI 2022) in JAX / Flax NNX, with its training.

The names most users need, importable from here (loaded on first use, so `import posebert_jax`
stays cheap and loads no JAX):

    from posebert_jax import load_config, train, load_model, refine, StreamingRefiner
    cfg = load_config("lafan")                      # a preset, a .py file or a saved config.json
    result = train(cfg, "runs/lafan")               # train (or resume) in a work dir
    model = load_model("weights.npz")               # an exported model (PoseBERT, Flax NNX)
    refine("runs/lafan", "take.bvh", "take_refined.bvh")   # denoise / fill a motion file

The layers below (posebert_jax.maths, .formats, .data, .models, .training, .evaluation,
.inference, .sweeps, .bench) are documented in the README's "Architecture" section.
"""

__version__ = "0.1.0"

# public name -> (module, attribute)
_PUBLIC = {
    "Config": ("posebert_jax.config.sections", "Config"),
    "PoseBERTConfig": ("posebert_jax.config.sections", "PoseBERTConfig"),
    "load_config": ("posebert_jax.config.loading", "load_config"),
    "apply_overrides": ("posebert_jax.config.loading", "apply_overrides"),
    "PoseBERT": ("posebert_jax.models.posebert", "PoseBERT"),
    "train": ("posebert_jax.training.train", "train_and_evaluate"),
    "load_trained": ("posebert_jax.training.train", "load_trained"),
    "load_model": ("posebert_jax.inference.export", "load_model"),
    "refine": ("posebert_jax.inference.refine_files", "refine_file"),
    "refine_rotmats": ("posebert_jax.inference.refine", "refine_rotmats"),
    "StreamingRefiner": ("posebert_jax.inference.streaming", "StreamingRefiner"),
}
__all__ = sorted(_PUBLIC) + ["KEEP_HEAP"]


def _opt_in_heap() -> bool:
    """POSEBERT_JAX_KEEP_HEAP=1 keeps freed heap memory from import on (see common/heap.py);
    by default importing the library leaves the allocator alone."""
    import os
    if os.environ.get("POSEBERT_JAX_KEEP_HEAP") != "1":
        return False
    from posebert_jax.common.heap import keep_freed_heap
    return keep_freed_heap()


KEEP_HEAP = _opt_in_heap()


def __getattr__(name):
    if name in _PUBLIC:
        import importlib
        module, attr = _PUBLIC[name]
        return getattr(importlib.import_module(module), attr)
    raise AttributeError(f"module 'posebert_jax' has no attribute {name!r}")


def __dir__():
    return sorted(list(globals()) + list(_PUBLIC))
