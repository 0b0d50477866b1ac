"""Data-parallel training over every device of every process, with `jax.sharding`.

    dp = setup(cfg.train.devices, cfg.train.batch_size)   # a 1-D Mesh over the devices, axis "data"
    params, opt_state = dp.replicate((params, opt_state))  # the same copy on every device
    batch = dp.put_batch(next(local_stream))               # this process's rows -> one global array
    params, opt_state, m = trainer.train_step(params, opt_state, batch, step)  # jit follows the data

Nothing in the train step knows about devices: `jax.jit` propagates the input shardings, so a
batch sharded along "data" and replicated parameters give per-device forward/backward passes on
B / n rows and an all-reduce of the gradients (the loss is a mean over the global batch, so the
result is the one-device step up to float summation order). The dropout bits are the same for any
sharding (`jax_threefry_partitionable`, on by default), so the same seed and global batch give the
same parameters on 1 or n devices.

Parameters and Adam moments are replicated, not sharded: the largest preset holds ~7.3M
parameters (~88 MB with both moments in fp32), which fits any accelerator many times over, while
sharding them (FSDP / ZeRO) would add an all-gather of the weights to every forward and backward
pass for memory nobody needs here.

Several hosts: one process per host, each calls `initialize_distributed` before any other JAX
call (the `train` CLI does it from `--coordinator/--num-processes/--process-id` or the
`JAX_COORDINATOR_ADDRESS` / `JAX_NUM_PROCESSES` / `JAX_PROCESS_ID` environment variables; with
`--distributed` alone JAX detects SLURM / Open MPI / Kubernetes). Each process then reads its own
share of the batches (`stream_kwargs`: process p of P takes batches p, p + P, ... of the stream of
B / P-row batches, so at every step the processes together hold exactly the windows one process
would have put in its B-row batch, and the data-iterator state, a step count, resumes on any number
of processes) and `put_batch` stitches the per-process rows into one global array. With one device
and one process every function here returns its input unchanged: single-device runs are exactly
what they were.
"""
from __future__ import annotations

import contextlib
import dataclasses
import logging
import os
from functools import partial
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import AxisType, Mesh, NamedSharding, PartitionSpec

from posebert_jax.config.errors import ConfigError

log = logging.getLogger(__name__)

DATA_AXIS = "data"

_ENV = {"coordinator": "JAX_COORDINATOR_ADDRESS", "num_processes": "JAX_NUM_PROCESSES",
        "process_id": "JAX_PROCESS_ID"}


def _env_int(name: str) -> int | None:
    text = os.environ.get(name)
    if text in (None, ""):
        return None
    try:
        return int(text)
    except ValueError:
        raise ConfigError(f"environment variable {name}={text!r} is not an integer") from None


def initialize_distributed(coordinator: str | None = None, num_processes: int | None = None,
                           process_id: int | None = None, *, auto: bool = False) -> bool:
    """Joins a multi-process JAX run (one process per host); call before any other JAX call.

    Missing arguments are read from JAX_COORDINATOR_ADDRESS ("host:port" of process 0),
    JAX_NUM_PROCESSES and JAX_PROCESS_ID. With none of them set and `auto` off this does nothing
    and returns False (a one-process run); `auto` lets JAX detect the cluster (SLURM, Open MPI,
    Kubernetes, Cloud TPU) for what is not given. Returns True when it initialised.
    """
    coordinator = coordinator or os.environ.get(_ENV["coordinator"]) or None
    num_processes = num_processes if num_processes is not None else _env_int(_ENV["num_processes"])
    process_id = process_id if process_id is not None else _env_int(_ENV["process_id"])
    if not auto and coordinator is None and num_processes is None and process_id is None:
        return False
    try:
        jax.distributed.initialize(coordinator_address=coordinator, num_processes=num_processes,
                                   process_id=process_id)
    except (ValueError, TypeError) as e:  # incomplete or inconsistent launch arguments
        raise ConfigError(
            f"cannot join the distributed run ({e}); give --coordinator HOST:PORT, "
            f"--num-processes N and --process-id I (or {', '.join(_ENV.values())}) on every "
            f"host, or run under SLURM / Open MPI with --distributed") from e
    log.info("process %d of %d, %d local of %d devices", jax.process_index(), jax.process_count(),
             jax.local_device_count(), jax.device_count())
    # a first collective while every process is here: CPU (gloo) collectives give up when the
    # processes reach their first one more than 30 s apart (e.g. compiling at different speeds)
    sync("posebert-jax start")
    return True


def is_primary() -> bool:
    """True on the process that writes the run's files (config.json, metrics.jsonl, checkpoint
    folders); with one process, always."""
    return jax.process_index() == 0


def on_primary(context):
    """`context` (e.g. the work dir lock) on the primary process, a no-op context elsewhere."""
    return context if is_primary() else contextlib.nullcontext()


class NullLog:
    """Stands in for the metrics log on the processes that do not write files."""

    def write(self, *args, **kwargs) -> None:
        pass

    def close(self) -> None:
        pass


def sync(name: str) -> None:
    """Waits until every process reaches the barrier `name` (same order everywhere); no-op with
    one process."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils
        multihost_utils.sync_global_devices(name)


def _global_copy(sharding: NamedSharding, x):
    """One global array of `sharding` from a value every process holds whole (kept as it is
    when it already has that sharding)."""
    if isinstance(x, jax.Array) and x.sharding == sharding:
        return x
    return jax.make_array_from_process_local_data(sharding, np.asarray(x), np.shape(x))


def global_tree(tree: Any) -> Any:
    """Several processes: every host-local leaf (NumPy, or a jax.Array on this process's devices
    only) -> one array replicated over all devices, the only kind Orbax saves or restores
    collectively. Every process must hold the same values. One process: `tree` unchanged."""
    if jax.process_count() == 1:
        return tree
    mesh = jax.make_mesh((jax.device_count(),), (DATA_AXIS,), axis_types=(AxisType.Auto,))
    rep = NamedSharding(mesh, PartitionSpec())
    return jax.tree.map(lambda x: x if isinstance(x, jax.Array) and not x.is_fully_addressable
                        else _global_copy(rep, x), tree)


@dataclasses.dataclass(frozen=True)
class DataParallel:
    """A 1-D device mesh (axis "data") and the global batch size it splits."""

    mesh: Mesh
    global_batch: int

    @property
    def num_devices(self) -> int:
        return int(self.mesh.devices.size)

    @property
    def process_count(self) -> int:
        return jax.process_count()

    @property
    def process_index(self) -> int:
        return jax.process_index()

    @property
    def local_batch(self) -> int:
        """Rows of the global batch this process reads (global batch / process count)."""
        return self.global_batch // self.process_count

    @property
    def active(self) -> bool:
        """Whether arrays need placing at all (one device: leave them as they are)."""
        return self.num_devices > 1 or self.process_count > 1

    @property
    def replicated(self) -> NamedSharding:
        return NamedSharding(self.mesh, PartitionSpec())

    @property
    def batch_sharding(self) -> NamedSharding:
        """Leading (batch) axis split over "data"; the other axes whole on each device."""
        return NamedSharding(self.mesh, PartitionSpec(DATA_AXIS))

    def replicate(self, tree: Any) -> Any:
        """The same copy of every leaf on every device of the mesh (params, optimizer state).

        Every process must pass identical values (the same seed's initialisation, or the same
        checkpoint)."""
        if not self.active:
            return tree
        if self.process_count == 1:
            return jax.device_put(tree, self.replicated)
        return jax.tree.map(partial(_global_copy, self.replicated), tree)

    def put_batch(self, batch: dict, *, same_on_every_process: bool = False) -> dict:
        """Per-process NumPy rows (local_batch, ...) -> global arrays (global_batch, ...), batch
        axis sharded over the devices. `same_on_every_process`: every process holds the whole
        global batch (the fixed validation batches) and keeps only its devices' rows."""
        if not self.active:
            return {k: jnp.asarray(v) for k, v in batch.items()}
        want = self.global_batch if same_on_every_process else self.local_batch
        rows = {np.shape(v)[0] for v in batch.values()}
        if rows != {want}:
            raise ValueError(f"put_batch: expected {want} rows per array on this process "
                             f"(global batch {self.global_batch}), got {sorted(rows)}")
        out = {}
        for k, v in batch.items():
            v = np.asarray(v)
            shape = v.shape if same_on_every_process else (v.shape[0] * self.process_count,
                                                            *v.shape[1:])
            out[k] = jax.make_array_from_process_local_data(self.batch_sharding, v, shape)
        return out

    def stream_kwargs(self) -> dict:
        """`data.make_train_dataset` arguments for this process's share of the training stream."""
        return {"batch_size": self.local_batch, "shard_index": self.process_index,
                "shard_count": self.process_count}

    def describe(self) -> dict:
        """JSON-ready summary for the run's records."""
        return {"num_devices": self.num_devices,
                "mesh": {"shape": {k: int(v) for k, v in self.mesh.shape.items()},
                         "axis_names": list(self.mesh.axis_names)},
                "process_count": self.process_count,
                "device_kind": self.mesh.devices.flat[0].device_kind,
                "global_batch": self.global_batch, "per_device_batch":
                    self.global_batch // self.num_devices}


def setup(devices: int, global_batch: int) -> DataParallel:
    """The mesh for `train.devices` (0 = every device of every process; k = the first k, one
    process only) and a global batch of `global_batch` rows. A batch that the device count does
    not divide, or more devices than exist, is a ConfigError saying what to change."""
    total = jax.device_count()
    if devices < 0:
        raise ConfigError(f"train.devices must be >= 0 (0 = all {total}), got {devices}")
    if devices > total:
        raise ConfigError(f"train.devices={devices} but only {total} device(s) are available "
                          f"({jax.devices()[0].platform}); use 0 for all of them")
    if jax.process_count() > 1 and devices not in (0, total):
        raise ConfigError(f"train.devices={devices}: a {jax.process_count()}-process run uses all "
                          f"{total} devices (set train.devices=0)")
    n = devices or total
    if global_batch % n:
        near = sorted({max(n, (global_batch // n) * n), -(-global_batch // n) * n})
        raise ConfigError(
            f"train.batch_size={global_batch} is not divisible by the {n} devices in use "
            f"(train.devices={devices}): choose a multiple of {n} (e.g. "
            f"{' or '.join(map(str, near))}) or train on fewer devices")
    if n == total:  # make_mesh orders devices so that each process owns one contiguous block
        mesh = jax.make_mesh((n,), (DATA_AXIS,), axis_types=(AxisType.Auto,))
    else:
        mesh = Mesh(np.array(jax.devices()[:n]), (DATA_AXIS,), axis_types=(AxisType.Auto,))
    return DataParallel(mesh, int(global_batch))
