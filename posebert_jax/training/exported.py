"""A jitted function whose traced program persists across processes (`jax.export`).

The persistent compilation cache (`compile_cache`) skips XLA's compile, but every process still
traces and lowers the program before it can look the compile up: ~3 s of Python for the
`lafan` train step on a 2-core CPU, most of what a warm `train` waits before its first step.
`PersistentJit(fn, static=..., donate_argnums=...)` behaves like `jax.jit(fn, donate_argnums)`,
and for each argument signature it loads the program's serialised `jax.export.Exported` from
a folder beside the compilation cache, or traces, exports and saves it (one atomic write: a
reader sees a whole entry or none). It then always runs the exported program, in the process
that exported it too, so every process compiles (or reads from the cache) the same one.

An entry's name is a hash of everything the traced program depends on: jax / jaxlib / flax /
optax / numpy versions, the source of this package, the backend, the trace-affecting JAX
options, `static` (the configuration the function closes over), and the arguments' pytree
structure, shapes and dtypes. Any failure (no folder, an unreadable entry, a program export
does not support, several devices) logs one line and falls back to the plain `jax.jit`;
`POSEBERT_JAX_COMPILE_CACHE=0` (or a process that never enabled the compilation cache) turns
it off. Entries beyond `MAX_ENTRIES` are removed, least recently used first.
"""
from __future__ import annotations

import functools
import hashlib
import logging
import os
import pickle
import sys
from pathlib import Path
from typing import Any, Callable

import jax
import numpy as np

from posebert_jax.common.files import atomic_write
from posebert_jax.training.compile_cache import cache_dir

__all__ = ["PersistentJit", "persisted_tree", "exported_dir", "MAX_ENTRIES"]

log = logging.getLogger(__name__)
FORMAT = 1
MAX_ENTRIES = 64
SUFFIX = ".exported"
# Options that change what tracing produces (the compile options are the XLA cache's business).
_TRACE_OPTIONS = ("jax_enable_x64", "jax_default_matmul_precision", "jax_default_prng_impl",
                  "jax_numpy_rank_promotion", "jax_numpy_dtype_promotion",
                  "jax_threefry_partitionable", "jax_enable_checks", "jax_debug_nans",
                  "jax_debug_infs")


def exported_dir() -> Path | None:
    """`<compilation cache folder>-exported`, or None when the compilation cache is off (turned
    off by POSEBERT_JAX_COMPILE_CACHE=0, or never enabled in this process)."""
    if cache_dir() is None:
        return None
    xla = jax.config.jax_compilation_cache_dir
    if not xla:
        return None
    xla = Path(xla)
    return xla.with_name(xla.name + "-exported")


@functools.lru_cache(maxsize=1)
def _source_hash() -> str:
    """The package's Python source: an edit to any module the program traces invalidates it."""
    root = Path(__file__).resolve().parents[1]
    h = hashlib.sha256()
    for path in sorted(root.rglob("*.py")):
        h.update(str(path.relative_to(root)).encode() + b"\0" + path.read_bytes() + b"\0")
    return h.hexdigest()


def _versions() -> list[str]:
    out = []
    for name in ("jax", "jaxlib", "flax", "optax", "numpy"):
        module = sys.modules.get(name)
        out.append(f"{name}={getattr(module, '__version__', None)}")
    return out


def _trace_options() -> list[str]:
    out = []
    for name in _TRACE_OPTIONS:
        try:
            out.append(f"{name}={getattr(jax.config, name)!r}")
        except (AttributeError, KeyError, ValueError):  # an option this JAX does not have
            pass
    return out


def _fingerprint(static: Any) -> bytes:
    if isinstance(static, bytes):
        return static
    if isinstance(static, str):
        return static.encode()
    return pickle.dumps(static, protocol=4)  # full contents (a repr would elide big arrays)


def _entry_hash(static: bytes, name: str, *more: str) -> str:
    """An entry's name: everything a persisted program or value depends on besides `more`."""
    device = jax.devices()[0]
    h = hashlib.sha256(static)
    for part in [f"format={FORMAT}", *_versions(), _source_hash(), name,
                 f"{device.platform}:{device.device_kind}:{jax.device_count()}",
                 *_trace_options(), *more]:
        h.update(b"\0" + part.encode())
    return h.hexdigest()[:32]


def _load_entry(path: Path, name: str, what: str, redo: str) -> dict | None:
    """The pickled entry at `path` (its use time refreshed: least recently used goes first in
    `_prune`), or None when there is none or it is unreadable (a foreign or damaged file: logged,
    then made again over it)."""
    try:
        blob = path.read_bytes()
    except FileNotFoundError:
        return None
    try:
        entry = pickle.loads(blob)
        if entry.get("format") != FORMAT:
            raise ValueError(f"format {entry.get('format')!r}, expected {FORMAT}")
    except Exception as e:
        log.warning("%s: unreadable persisted %s %s (%s: %s); %s", name, what, path,
                    type(e).__name__, e, redo)
        return None
    try:
        os.utime(path)
    except OSError:
        pass
    return entry


def _signature(leaves) -> tuple:
    return tuple((x.shape, x.dtype, x.weak_type) for x in leaves)


class PersistentJit:
    """`jax.jit(fn, donate_argnums=donate_argnums)` (positional arguments only) whose traced
    program is kept on disk. `static`: what `fn` closes over (str, bytes, or any picklable
    object: a config), part of every entry's name. `name`: the entries' file prefix.
    `folder`: where the entries live (default `exported_dir()`; None: plain jit)."""

    def __init__(self, fn: Callable, *, static: Any, donate_argnums: tuple[int, ...] = (),
                 name: str | None = None, folder: Path | str | None | object = ...):
        self.fn = fn
        self._folder = folder  # ...: exported_dir() when first called
        self.donate_argnums = tuple(donate_argnums)
        self.jitted = jax.jit(fn, donate_argnums=self.donate_argnums)
        self.name = name or getattr(getattr(fn, "func", fn), "__name__", "fn")
        try:
            self._static = _fingerprint(static)
        except Exception as e:  # unpicklable: this function cannot be named, so it is not kept
            log.warning("%s: static part cannot be fingerprinted (%s: %s); plain jit",
                        self.name, type(e).__name__, e)
            self._static = None
        self._runs: dict = {}  # (in_tree, signature) -> run(args, leaves)
        self.sources: dict = {}  # the same keys -> "loaded" | "exported" | "jit" (for tests, logs)

    def lower(self, *args, **kwargs):
        """The plain jit's lowering (cost analysis, FLOP counts)."""
        return self.jitted.lower(*args, **kwargs)

    def __call__(self, *args):
        leaves, in_tree = jax.tree.flatten(args)
        try:
            key = (in_tree, _signature(leaves))
        except AttributeError:  # a leaf that is not a JAX array (a Python scalar, NumPy)
            return self.jitted(*args)
        run = self._runs.get(key)
        if run is None:
            run = self._runs[key] = self._prepare(args, leaves, in_tree, key)
        return run(args, leaves)

    def _plain(self, args, leaves):
        return self.jitted(*args)

    def _prepare(self, args, leaves, in_tree, key):
        self.sources[key] = "jit"
        try:
            folder = exported_dir() if self._folder is ... else self._folder
            if folder is None or self._static is None:
                return self._plain
            if any(isinstance(x, jax.core.Tracer) for x in leaves):  # called inside a trace
                return self._plain
            if len({d for x in leaves for d in x.sharding.device_set}) != 1:
                log.debug("%s: arguments on several devices: plain jit", self.name)
                return self._plain
            folder = Path(folder)
            path = folder / f"{self.name}-{self._entry_hash(key)}{SUFFIX}"
            entry = _load_entry(path, self.name, "program", "exporting it again")
            source = "loaded"
            if entry is None:
                entry, source = self._export(in_tree, leaves), "exported"
                folder.mkdir(parents=True, exist_ok=True)
                atomic_write(path, pickle.dumps(entry, protocol=4))
                _prune(folder)
            exported = jax.export.deserialize(bytearray(entry["exported"]))
            run = self._runner(exported, entry["out_tree"], args)
        except Exception as e:  # any failure costs the trace it meant to save, nothing more
            self._fall_back(e)
            return self._plain
        self.sources[key] = source

        def first(args, leaves):
            """The first call lowers the exported program: a failure there (before anything
            ran, so before any donation) falls back too."""
            try:
                out = run(args, leaves)
            except Exception as e:
                if any(x.is_deleted() for x in leaves):
                    raise
                self._fall_back(e)
                self._runs[key], self.sources[key] = self._plain, "jit"
                return self._plain(args, leaves)
            self._runs[key] = run
            return out
        return first

    def _fall_back(self, e: Exception) -> None:
        log.warning("%s: no persisted program (%s: %s); tracing it as usual", self.name,
                    type(e).__name__, e)

    def _entry_hash(self, key) -> str:
        in_tree, signature = key
        return _entry_hash(self._static, self.name, f"donate={self.donate_argnums}",
                           str(in_tree), repr(signature))


    def _export(self, in_tree, leaves) -> dict:
        """Exports `fn` over the flat leaves: the exported calling convention then holds only
        tuples and lists (custom nodes such as nnx.State need no serialisation registry), and
        the output structure travels beside it."""
        out_trees = []

        def flat(*flat_args):
            out_leaves, out_tree = jax.tree.flatten(self.fn(*jax.tree.unflatten(in_tree,
                                                                              flat_args)))
            out_trees.append(out_tree)
            return out_leaves
        specs = [jax.ShapeDtypeStruct(x.shape, x.dtype, weak_type=x.weak_type) for x in leaves]
        exported = jax.export.export(jax.jit(flat))(*specs)
        return {"format": FORMAT, "name": self.name, "out_tree": out_trees[-1],
                "exported": bytes(exported.serialize())}

    def _runner(self, exported, out_tree, args):
        start, donate = 0, []
        for i, a in enumerate(args):
            n = len(jax.tree.leaves(a))
            if i in self.donate_argnums:
                donate.extend(range(start, start + n))
            start += n
        call = jax.jit(exported.call, donate_argnums=tuple(donate))

        def run(args, leaves):
            return jax.tree.unflatten(out_tree, call(*leaves))
        return run


VALUES_SUFFIX = ".values"
MAX_VALUE_ENTRIES = 16
MAX_VALUE_BYTES = 64 * 2**20


def persisted_tree(name: str, static: Any, compute: Callable[[], Any], *,
                   folder: Path | str | None | object = ...) -> Any:
    """`compute()` (a pytree of arrays that is a pure function of this package's code, the
    library versions, the backend and `static`), kept on disk beside the persisted programs: a
    later process loads it instead of computing it. For a model's initial parameters: loading
    them costs ~10 ms, computing them means loading and running the constructor's program
    (~0.6 s for `lafan` on a 2-core CPU). Leaves come back as device arrays; a tree above
    MAX_VALUE_BYTES is not kept; an unreadable entry is computed and written again. Off as the
    programs are (no folder, POSEBERT_JAX_COMPILE_CACHE=0)."""
    folder = exported_dir() if folder is ... else folder
    if folder is None:
        return compute()
    path = Path(folder) / f"{name}-{_entry_hash(_fingerprint(static), name)}{VALUES_SUFFIX}"
    entry = _load_entry(path, name, "values", "computing them again")
    if entry is not None:
        return jax.tree.unflatten(entry["tree"], [jax.device_put(x) for x in entry["leaves"]])
    leaves, tree = jax.tree.flatten(compute())
    host = [np.asarray(x) for x in leaves]
    # returned as a later process gets them (device_put of NumPy arrays): arrays made by a
    # program are committed to their device, and a jit called on them is another program than
    # one called on the loaded ones (measured: the first warm `train` compiled its step again)
    out = jax.tree.unflatten(tree, [jax.device_put(x) for x in host])
    if sum(x.nbytes for x in host) <= MAX_VALUE_BYTES:
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            atomic_write(path, pickle.dumps({"format": FORMAT, "name": name, "tree": tree,
                                             "leaves": host}, protocol=4))
            _prune(path.parent, VALUES_SUFFIX, MAX_VALUE_ENTRIES)
        except Exception as e:  # not kept: the next process computes them again
            log.warning("%s: values not persisted (%s: %s)", name, type(e).__name__, e)
    return out


def _prune(folder: Path, suffix: str = SUFFIX, keep: int | None = None) -> None:
    keep = MAX_ENTRIES if keep is None else keep
    entries = []
    for path in folder.glob(f"*{suffix}"):
        try:
            entries.append((path.stat().st_mtime, path))
        except OSError:  # another process removed it first
            pass
    for _, old in sorted(entries, reverse=True)[keep:]:
        try:
            old.unlink()
        except OSError:  # another process removed it first
            pass
