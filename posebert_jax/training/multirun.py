"""K training runs in one jitted program: `jax.vmap` of the pure train step over a leading K axis.

    from posebert_jax.training.multirun import train_vmapped
    results = train_vmapped([cfg_seed0, cfg_seed1, ...], ["runs/s0", "runs/s1", ...])
    posebert-jax sweep experiments/STUDY.py --vmap 8     # groups a study's points by 8
    python -m posebert_jax.bench.multirun --k 8 --steps 30   # throughput: K vmapped vs K sequential

K runs that share every shape train as one program whose parameters and optimizer state carry
a leading (K, ...) axis. It pays where the lone step is small and leaves the device idle
(accelerators, small batches): once a step is bound by its kernels, K vmapped steps cost about
K lone ones (`posebert_jax.bench.multirun` measures it); `sweep --jobs` uses a CPU's cores as
well. What may differ between the members (`VMAPPABLE_*`): the seed (init, dropout, data order),
the learning rate (optimizer updates are linear in it: each member's update is the shared
optimizer's update times lr_k / lr_0, the same optimizer state layout as a lone run), the masked
/ translation loss weights (traced arguments of the loss), and everything the data pipeline alone
reads (mask.*, augment.*, the window start stride): each member has its own data stream,
validation batches, work dir, metrics.jsonl and checkpoints in the lone run's format, so a
member's dir can be evaluated, exported or resumed by `posebert-jax train` as if it had run alone.

The step is `step.train_step` itself, given each member's dropout key, learning-rate scale and
loss weights as traced arguments, and the loop is the lone run's `loop.run_loop`, so a member
follows the lone run whatever the step computes. The dropout keys are threefry keys, whose bits
are the same under vmap, so a member draws the lone run's dropout masks too.
"""
from __future__ import annotations

import dataclasses
from contextlib import ExitStack
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax

from posebert_jax.common.files import flatten
from posebert_jax.config.loading import to_dict
from posebert_jax.config.sections import Config
from posebert_jax.training.step import train_step

# Config keys that may differ between the members of one vmapped group (everything else must
# be equal). Sections listed whole are read by the data pipeline only.
VMAPPABLE_KEYS = ("train.seed", "optim.lr", "train.masked_weight", "train.translation_weight",
                  "data.stride", "name")
VMAPPABLE_SECTIONS = ("mask", "augment")


class MultiRunError(ValueError):
    """Configs that cannot train as one vmapped group."""


def _shared_part(cfg: Config) -> dict:
    return {k: v for k, v in flatten(to_dict(cfg)).items()
            if k not in VMAPPABLE_KEYS and k.split(".")[0] not in VMAPPABLE_SECTIONS}


def group_key(cfg: Config) -> str:
    """Configs with the same key can be one vmapped group."""
    return repr(sorted(_shared_part(cfg).items()))


def check_group(cfgs: list[Config]) -> None:
    """Raises MultiRunError naming the first key (outside VMAPPABLE_*) on which members differ."""
    if not cfgs:
        raise MultiRunError("a vmapped group needs at least one config")
    ref = _shared_part(cfgs[0])
    for i, c in enumerate(cfgs[1:], 1):
        cur = _shared_part(c)
        diff = sorted(k for k in set(ref) | set(cur) if ref.get(k) != cur.get(k))
        if diff:
            raise MultiRunError(f"member {i} differs from member 0 in {diff[:5]}: only "
                                f"{VMAPPABLE_KEYS[:-1]} and the {VMAPPABLE_SECTIONS} sections "
                                "may differ within a vmapped group")


# ------------------------------------------------------------------------------ the step
def _scaled(tx: optax.GradientTransformation, scale) -> optax.GradientTransformation:
    """`tx` with its updates multiplied by `scale`; the same state as `tx` (a lone run's)."""
    def update(grads, state, params=None):
        updates, state = tx.update(grads, state, params)
        return jax.tree.map(lambda u: (u * scale).astype(u.dtype), updates), state
    return optax.GradientTransformation(tx.init, update)


def make_vmapped_step(trainer, width: int | None = None):
    """jit(vmap(train_step)): (params[K], opt_state[K], batch[K], step, keys[K], hp[K]) ->
    (params[K], opt_state[K], metrics[K]) for members sharing `trainer`'s graph, optimizer and
    loss; hp = {"lr_scale", "masked_weight", "translation_weight"} (K,) float32 arrays
    (`member_hparams`). Params and optimizer state are donated.

    width: members per vmapped chain (None = all K in one vmap). With width < K the program holds
    ceil(K / width) independent vmapped chains, which XLA:CPU's thunk executor may run side by
    side on several cores (`python -m posebert_jax.bench.multirun` times them); same maths."""
    graphdef, tx, loss = trainer.graphdef, trainer.tx, trainer.loss

    def member(params, opt_state, batch, step, key, hp):
        member_loss = dataclasses.replace(loss, masked_weight=hp["masked_weight"],
                                          translation_weight=hp["translation_weight"])
        return train_step(graphdef, _scaled(tx, hp["lr_scale"]), member_loss, params, opt_state,
                          batch, step, key)

    vm = jax.vmap(member, in_axes=(0, 0, 0, None, 0, 0))
    if width is None:
        return jax.jit(vm, donate_argnums=(0, 1))
    return jax.jit(_chains(vm, width), donate_argnums=(0, 1))


def _chains(vm, width: int):
    """vm over ceil(K / width) groups of members, side by side in one program."""
    if width < 1:
        raise MultiRunError(f"width must be >= 1, got {width}")

    def chains(params, opt_state, batch, step, keys, hp):
        K = keys.shape[0]
        outs = []
        for g in range(0, K, width):  # static: the group size is part of the shapes
            part = lambda t: jax.tree.map(lambda x: x[g:g + width], t)  # noqa: E731
            outs.append(vm(part(params), part(opt_state), part(batch), step, keys[g:g + width],
                           part(hp)))
        return jax.tree.map(lambda *xs: jnp.concatenate(xs), *outs)

    return chains


def fed_arrays(feeds: list, cfgs: list[Config]) -> tuple[dict, dict, jax.Array]:
    """What `member_batches` takes besides the windows: the store once on the device, every
    member's window tables stacked, every member's data key."""
    from posebert_jax.training.device_batches import STORE_ARRAYS
    store = jax.device_put({k: feeds[0].arrays[k] for k in STORE_ARRAYS})
    n = max(map(len, feeds))
    tables = stack([jax.device_put(_padded_tables(f, n)) for f in feeds])
    return store, tables, jnp.stack([f.data_key(c.train.seed) for f, c in zip(feeds, cfgs)])


def _padded_tables(feed, n: int) -> dict:
    """A feed's window tables padded to n windows (members with another stride have another
    count; the padding is never indexed: each member draws from its own windows)."""
    from posebert_jax.training.device_batches import STORE_ARRAYS
    return {k: np.pad(v, (0, n - len(v)), mode="edge") for k, v in feed.arrays.items()
            if k not in STORE_ARRAYS}


def member_batches(feeds: list):
    """jit of (store, tables[K], windows[K], data_keys[K]) -> batch[K]: every member's batch from
    its own window stream (`device_batches`), one vmapped batch function when the members draw
    alike, else one per member, in one program."""
    alike = len({f.draw_signature() for f in feeds}) == 1

    def run(store, tables, windows, key_data):
        keys = jax.random.wrap_key_data(key_data)
        if alike:
            return jax.vmap(lambda t, w, k: feeds[0].batch(dict(store, **t), w, k))(
                tables, windows, keys)
        parts = [f.batch(dict(store, **jax.tree.map(lambda x: x[i], tables)),
                         jax.tree.map(lambda x: x[i], windows), keys[i])
                 for i, f in enumerate(feeds)]
        return jax.tree.map(lambda *xs: jnp.stack(xs), *parts)

    return jax.jit(run)


class _Zipped:
    """Every member's window iterator read together: next = their window batches stacked, the
    state = the list of their states (what `PrefetchedBatches` looks ahead over)."""

    def __init__(self, iters: list):
        self.iters = iters

    def __next__(self) -> dict:
        return stack_host_batches([next(it) for it in self.iters])

    def get_state(self) -> list:
        return [it.get_state() for it in self.iters]

    def set_state(self, states: list) -> None:
        for it, st in zip(self.iters, states):
            it.set_state(st)


class GroupBatches:
    """The vmapped runner's batches on the device feed: every member's window stream read
    together, their batches built by one program (`member_batches`) one step ahead of the step
    (`device_batches.PrefetchedBatches`). `member(k)` is member k's iterator state for its
    RunBook (get_state / set_state at the batch last returned)."""

    def __init__(self, iters: list, feeds: list, cfgs: list[Config]):
        from posebert_jax.training.device_batches import PrefetchedBatches
        store, tables, keys = fed_arrays(feeds, cfgs)
        key_data, make = jax.random.key_data(keys), member_batches(feeds)
        self.batches = PrefetchedBatches(_Zipped(iters),
                                         lambda w: make(store, tables, w, key_data))

    def __next__(self) -> dict:
        return next(self.batches)

    def member(self, k: int) -> "_MemberStream":
        return _MemberStream(self.batches, k)


class _MemberStream:
    """Member k's view of a group's batch iterator: what its RunBook saves and restores."""

    def __init__(self, batches, k: int):
        self.batches, self.k = batches, k

    def get_state(self):
        return self.batches.get_state()[self.k]

    def set_state(self, state) -> None:
        states = list(self.batches.get_state())
        states[self.k] = state
        self.batches.set_state(states)


def stack(trees: list) -> Any:
    return jax.tree.map(lambda *xs: jnp.stack(xs), *trees)


def stack_host_batches(batches: list[dict]) -> dict:
    """K host batches (dicts of NumPy arrays) -> one device batch with a leading K axis: stacked
    on the host, one transfer per key (not K transfers and a stack op per key)."""
    return {k: jnp.asarray(np.stack([np.asarray(b[k]) for b in batches])) for k in batches[0]}


def unstack(tree, k: int) -> Any:
    return jax.tree.map(lambda x: x[k], tree)


def member_hparams(cfgs: list[Config]) -> dict:
    lr0 = cfgs[0].optim.lr
    return {"lr_scale": jnp.asarray([c.optim.lr / lr0 for c in cfgs], jnp.float32),
            "masked_weight": jnp.asarray([c.train.masked_weight for c in cfgs], jnp.float32),
            "translation_weight": jnp.asarray([c.train.translation_weight for c in cfgs], jnp.float32)}


# ------------------------------------------------------------------------------ the runner
def train_vmapped(cfgs: list[Config], workdirs: list[str | Path], *, store=None,
                  progress: bool = True, accept_store_change: bool = False) -> list[dict]:
    """Trains K configs (one vmapped group, see `check_group`) in their own work dirs.

    Each dir gets what `train_and_evaluate` writes (config.json, metrics.jsonl, checkpoints/,
    best/), resumable by either runner; all members must be at the same step (fresh, or
    interrupted together). Returns one dict per member with the keys of
    `train_and_evaluate`'s result except "trainer" / "params" / "last_params", plus
    "vmapped_members" (K).
    """
    from posebert_jax.data import pipeline as data_lib
    from posebert_jax.data.derived import resolve_model_config
    from posebert_jax.data.fingerprint import store_fingerprint
    from posebert_jax.training.device_batches import DeviceFeed
    from posebert_jax.training.device_batches import describe as describe_feed
    from posebert_jax.training.loop import RunBook, run_loop
    from posebert_jax.training.train import Trainer, make_val_batches, open_store
    from posebert_jax.training.workdir import WorkdirLock, refuse_linked_run_files

    if len(cfgs) != len(workdirs):
        raise MultiRunError(f"{len(cfgs)} configs for {len(workdirs)} work dirs")
    check_group(cfgs)
    if len({str(Path(w).resolve()) for w in workdirs}) != len(workdirs):
        raise MultiRunError("two members share a work dir")
    store = open_store(cfgs[0]) if store is None else store
    model_cfg = resolve_model_config(cfgs[0], store)
    cfgs = [dataclasses.replace(c, model=model_cfg) for c in cfgs]
    fingerprint = store_fingerprint(store)
    books, states = [], []
    with ExitStack() as locks:
        feeds = [DeviceFeed.for_config(cfg, store) for cfg in cfgs]
        if any(f is None for f in feeds):
            feeds = None  # every member on the host pipeline
        group = None if feeds is None else GroupBatches(
            [iter(f.stream()) for f in feeds], feeds, cfgs)
        for i, (cfg, wd) in enumerate(zip(cfgs, workdirs)):
            wd = Path(wd)
            trainer = Trainer(cfg, model_cfg, store.skeleton)
            # on the device feed each book saves and restores its member's part of the group
            it = iter(data_lib.make_train_dataset(cfg, store)) if group is None else group.member(i)
            val = make_val_batches(cfg, store) if cfg.train.eval_every else []
            wd.mkdir(parents=True, exist_ok=True)
            refuse_linked_run_files(wd)
            locks.enter_context(WorkdirLock(wd))
            books.append(RunBook(cfg, wd, trainer, it, val, store_fingerprint=fingerprint,
                                 accept_store_change=accept_store_change, skeleton=store.skeleton))
            states.append(books[-1].open())
        steps0 = {b.loop.step for b in books}
        if len(steps0) != 1:
            raise MultiRunError(f"members are at different steps {sorted(steps0)}: train them alone")
        K = len(books)
        vstep = make_vmapped_step(books[0].trainer)
        keys = jnp.stack([b.trainer.base_key for b in books])
        hp = member_hparams(cfgs)

        def step_fn(params, opt_state, batch, step):
            return vstep(params, opt_state, batch, step, keys, hp)
        if group is None:
            def next_batch():
                return stack_host_batches([next(b.data_iter) for b in books])
        else:
            next_batch = group.__next__
        _, _, seconds, start_step = run_loop(
            books, stack([s.params for s in states]), stack([s.opt_state for s in states]),
            step_fn, next_batch,
            member=unstack, record={"vmapped_members": K, **describe_feed(feeds and feeds[0])},
            stop_on_nonfinite=True,
            progress=progress, desc=f"train x{K}", show_losses=False)
        return [dict(b.result(seconds, start_step), vmapped_members=K) for b in books]
