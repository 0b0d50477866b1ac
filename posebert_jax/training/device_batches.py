"""The training batch built on the device: the host sends window indices only.

    feed = DeviceFeed.for_config(cfg, store)        # None: this config needs the host pipeline
    make = batch_fn(feed, feed.device_arrays(), feed.data_key(seed))   # jitted, kept on disk
    batches = PrefetchedBatches(iter(feed.stream(batch_size=32, seed=0)), make)
    batch = next(batches)   # `pipeline.BATCH_KEYS`; the next one is already being computed

Why: the host pipeline (`data.pipeline`, NumPy) costs milliseconds of Python per batch, which
would hold back any accelerator and scales with the members of a vmapped sweep; an index batch
costs microseconds. The batch program runs one step ahead of the step, so on a CPU it overlaps
with the step's own work. grain still decides which windows come in which order, and its
iterator state still goes into every checkpoint; every random draw comes from the window's own
key, fold_in(data key, its position in the stream) (`device_draws`), so the batches do not
depend on the number of processes or devices, and a resumed run sees the same batches.

What it computes is `pipeline.TrainBatch`'s, for the "rotations" representation without the
camera variant: time-warp (slerp), reversal, mirror, yaw -> clean targets; R @ exp(eps) -> noisy;
frames replaced by the pose of a random frame of another window of the batch; 6D inputs, zeros
on masked frames. The draws follow the same laws, from other random streams
(tests/test_device_batches.py).
"""
from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from posebert_jax.config.sections import Config
from posebert_jax.data import pipeline as data_lib
from posebert_jax.training import device_draws as dd
from posebert_jax.training import row_maths as rm

__all__ = ["DeviceFeed", "STORE_ARRAYS", "feed_kind", "DEVICE_STORE_MAX_BYTES", "PrefetchedBatches",
           "batch_fn", "describe"]

STORE_ARRAYS = ("rot6d", "root")  # the store's frames; the other arrays index its windows
DEVICE_STORE_MAX_BYTES = 2 << 30  # "auto" keeps larger stores on the host
_HIGHEST = jax.lax.Precision.HIGHEST  # 3x3 products exact in f32 on every backend (no TF32)


def feed_kind(cfg: Config, store) -> str:
    """"device" or "host": where `cfg`'s training batches are computed (`DataConfig.feed`)."""
    d = cfg.data
    fits = d.representation == "rotations" and not d.use_camera
    if d.feed == "host" or (d.feed == "auto" and not fits):
        return "host"
    if not fits:
        raise ValueError(f"data.feed='device' needs representation 'rotations' without the camera "
                         f"variant, got {d.representation!r} (camera={d.use_camera}); use "
                         f"data.feed=host or auto")
    size = store.rotations.nbytes + store.root_translation.nbytes
    if d.feed == "auto" and size > DEVICE_STORE_MAX_BYTES:
        return "host"
    return "device"


class DeviceFeed:
    """A store's training windows for `cfg`, as device arrays plus the jittable batch function."""

    def __init__(self, cfg: Config, store, split=None, *, augment: bool = True,
                 sequence_filter=None):
        store = data_lib._open_store(store)
        self.cfg = cfg
        self.aug = cfg.augment if augment else data_lib.no_augmentation(cfg.augment)
        self.mask_cfg = cfg.mask
        split = cfg.data.train_split if split is None else split
        self.source = data_lib.window_source(cfg, store, split, self.aug, sequence_filter)
        up, spec = data_lib.up_axis_and_mirror(store, self.aug)
        self.up = {"x": 0, "y": 1, "z": 2}[up]
        self.mirror_spec = spec
        self.can_mirror = spec is not None and self.aug.mirror
        sk = store.skeleton
        self.T, self.J = self.source.window, int(sk.num_joints)
        self.frame_step = int(cfg.data.frame_step)
        self.root_offset = np.asarray(sk.offsets[0], np.float32)
        src = self.source
        s = src.seq_index
        n = src.seq_length[s]
        L = np.minimum(src.context, n)
        span0 = np.minimum(src.starts, n - L)
        self.arrays = {  # per window: first frame of its span, span length, window offset in it
            "f0": (src.seq_start[s] + span0).astype(np.int32), "L": L.astype(np.int32),
            "offset": (src.starts - span0).astype(np.int32),
            # component-major (6, F, J): the batch maths runs on long rows (`row_maths`)
            "rot6d": np.ascontiguousarray(np.moveaxis(np.asarray(store.rotations,
                                                                 np.float32), -1, 0)),
            "root": np.asarray(store.root_translation, np.float32)}

    @classmethod
    def for_config(cls, cfg: Config, store, split=None, **kw) -> "DeviceFeed | None":
        """The device feed of `cfg` (`DataConfig.feed`), or None when it trains on the host."""
        store = data_lib._open_store(store)
        return cls(cfg, store, split, **kw) if feed_kind(cfg, store) == "device" else None

    def draw_signature(self) -> tuple:
        """Equal for two feeds whose batch functions are the same program (the same draws and
        maths; their windows may differ): what lets a vmapped sweep build its members' batches
        with one vmapped function."""
        sp = self.mirror_spec if self.can_mirror else None
        mirror = None if sp is None else tuple(np.asarray(a).tobytes() for a in (
            sp.perm, sp.rest_sign, sp.world_sign))
        return (self.T, self.J, self.frame_step, self.aug, self.mask_cfg, self.up,
                self.can_mirror, mirror, self.root_offset.tobytes())

    def device_arrays(self) -> dict:
        """`arrays` as device arrays (one transfer of the store; keep the result)."""
        return jax.device_put(self.arrays)

    def __len__(self) -> int:
        return len(self.source)

    def stream(self, **kw):
        """`pipeline.make_window_stream` over this feed's windows (batch_size, seed, shards)."""
        return data_lib.make_window_stream(self.cfg, self.source, **kw)

    @staticmethod
    def data_key(seed: int) -> jax.Array:
        """The root of every window's key (not the dropout key: that is key(seed) folded with
        the step)."""
        return jax.random.split(jax.random.key(int(seed)))[1]

    # ------------------------------------------------------------------------------ draws
    def draws(self, arrays: dict, windows: dict, data_key) -> dict:
        """Every window's random draws and its source frames: the keys of
        `pipeline.WindowDraws`'s output (rot6d_0, rot6d_1, w, root, mirror, yaw, eps, mask,
        valid; rot6d_0 / rot6d_1 component-major (6, B, T, J)) plus the random-pose swap (swap
        (B, T) bool, swap_row, swap_frame (B, T))."""
        T, a, m = self.T, self.aug, self.mask_cfg
        idx = windows["window"]
        B = idx.shape[0]
        keys = jax.vmap(lambda p: jax.random.fold_in(data_key, p))(windows["position"])
        f0, L, off = arrays["f0"][idx], arrays["L"][idx], arrays["offset"][idx]

        def one(key, L, off, row):
            k = jax.random.split(key, 8)
            t0, speed, nvalid = dd.window_times(k[0], L, off, T, a, self.frame_step)
            rev = (jax.random.uniform(k[1]) < a.reverse_prob) if a.reverse else False
            i0, i1, w = dd.warp_and_reverse(t0, speed, L, nvalid, T, rev)
            out = {"i0": i0, "i1": i1, "w": w, "nvalid": nvalid,
                   "mirror": ((jax.random.uniform(k[2]) < a.mirror_prob) if self.can_mirror
                              else jnp.bool_(False)).astype(jnp.float32),
                   "yaw": (jnp.deg2rad(jax.random.uniform(k[3], minval=-a.yaw_range_deg,
                                                          maxval=a.yaw_range_deg))
                           if a.yaw else jnp.float32(0.0)),
                   "mask": dd.window_mask(k[4], nvalid, T, m)}
            eps = dd.window_eps(k[5], T, self.J, m)
            if eps is not None:
                out["eps"] = eps
            if m.random_pose and m.random_pose_fraction > 0:
                ks, kb = jax.random.split(k[6])
                t = jnp.arange(T)
                out["swap"] = jax.random.uniform(ks, (T,)) < m.random_pose_fraction
                if B > 1:  # a random frame of another window, uniform over the other B - 1
                    kr, kt = jax.random.split(kb)
                    out["swap_row"] = (row + dd.uniform_ints(kr, 1, B - 1, (T,))) % B
                    out["swap_frame"] = dd.uniform_ints(kt, 0, T - 1, (T,))
                else:  # a random other frame of the same window
                    out["swap_row"] = jnp.full((T,), row)
                    out["swap_frame"] = (t + dd.uniform_ints(kb, 1, max(T, 2) - 1, (T,))) % T
            return out

        d = jax.vmap(one)(keys, L, off, jnp.arange(B))
        frames0, frames1 = f0[:, None] + d.pop("i0"), f0[:, None] + d.pop("i1")
        w = d["w"]
        r0, r1 = arrays["root"][frames0], arrays["root"][frames1]
        nvalid = d.pop("nvalid")
        return dict(d, rot6d_0=arrays["rot6d"][:, frames0], rot6d_1=arrays["rot6d"][:, frames1],
                    root=r0 + w[..., None] * (r1 - r0),
                    valid=(jnp.arange(T)[None, :] < nvalid[:, None]).astype(jnp.float32))

    # ------------------------------------------------------------------------------ apply
    def clean(self, d: dict):
        """The augmented clean motion, as `pipeline.BatchTransform.clean`: (9 rotation rows of
        shape (B T J,) (`row_maths`; frame-major, joint minor), root (B, T, 3)).

        Mirror and yaw act on the 6D source frames, before 6D -> matrix and slerp, as
        elementwise maps that XLA fuses into that one pass (no pass of their own over the
        batch): mirroring conjugates every rotation by diagonal reflections, which Gram-Schmidt
        and slerp commute with (so do both columns' entries' signs), and reads the joints in
        swapped order; yaw left-multiplies the root rotation, which they commute with too."""
        x0, x1 = d["rot6d_0"], d["rot6d_1"]              # (6, B, T, J) component-major
        B, T, J = x0.shape[1:]
        N = B * T * J
        tr = d["root"]
        off = jnp.asarray(self.root_offset)
        if self.can_mirror:
            # a select between the frames and their static joint permutation: measured 0.4-0.8
            # ms less per lafan batch than a take_along_axis with per-window joint indices
            sp = self.mirror_spec
            rs, ws = np.asarray(sp.rest_sign, np.float32), np.asarray(sp.world_sign, np.float32)
            flip = (d["mirror"] > 0)[None, :, None, None]                        # (1, B, 1, 1)
            # sign of 6D entry c = (row i, column j) of joint k: M_r R M_r, M_w R M_r at the root
            sign = np.stack([np.where(np.arange(J) == 0, ws[c // 2], rs[c // 2]) * rs[c % 2]
                             for c in range(6)]).astype(np.float32)[:, None, None, :]  # (6,1,1,J)
            perm = np.asarray(sp.perm)
            x0 = jnp.where(flip, x0[..., perm] * sign, x0)
            x1 = jnp.where(flip, x1[..., perm] * sign, x1)
            tr = jnp.where(flip[0], (tr + off) * ws - off, tr)
        if self.aug.yaw:
            Q = _axis_rotmat(d["yaw"], self.up)                                   # (B, 3, 3)

            def turn(x):  # Q @ each 6D column of joint 0, written back into joint 0 only
                r, q = x[..., 0], Q[:, :, :, None]                                # (6, B, T)
                cols = [[q[:, i, 0] * r[0 + j] + q[:, i, 1] * r[2 + j] + q[:, i, 2] * r[4 + j]
                         for j in range(2)] for i in range(3)]
                return x.at[..., 0].set(jnp.stack([cols[c // 2][c % 2] for c in range(6)]))
            x0, x1 = turn(x0), turn(x1)
            pivot = (tr[:, 0] + off).at[:, self.up].set(0.0)
            dlt = pivot - jnp.einsum("bij,bj->bi", Q, pivot, precision=_HIGHEST)
            tr = jnp.einsum("bij,btj->bti", Q, tr + off, precision=_HIGHEST) + dlt[:, None] - off
        # flat rows: XLA:CPU vectorises 1-D loops; a broadcast inside a (B, T, J) fusion does
        # not (measured 0.96 ms against 4.6 ms for this slerp)
        w = jnp.repeat(d["w"].reshape(-1), J)
        R0 = rm.from_sixd(x0.reshape(6, N).T)
        R = rm.slerp(R0, rm.from_sixd(x1.reshape(6, N).T), w)
        R = tuple(jnp.where(w > 0, r, r0) for r, r0 in zip(R, R0))
        return R, tr

    def apply(self, d: dict) -> dict:
        """Draws + frames (`draws`) -> the batch (`pipeline.BATCH_KEYS`)."""
        R, tr = self.clean(d)
        mask = d["mask"]
        B, T = mask.shape
        J = self.J
        noisy = R
        if "eps" in d:
            e = d["eps"].reshape(B, 3, T * J)                 # (B, 3, T, J) per window
            noisy = rm.matmul(R, rm.from_rotvec(*(e[:, c].reshape(-1) for c in range(3))))
        x = rm.to_sixd(noisy).reshape(B, T, J, 6)
        if "swap" in d:
            x = jnp.where(d["swap"][..., None, None], x[d["swap_row"], d["swap_frame"]], x)
        return {"inputs": x.reshape(B, T, J * 6) * mask[..., None], "mask": mask,
                "valid": d["valid"], "target_rotmats": rm.to_matrices(R).reshape(B, T, J, 3, 3),
                "target_root": tr}

    def batch(self, arrays: dict, windows: dict, data_key) -> dict:
        """The training batch of these windows (jittable): `apply(draws(...))`."""
        return self.apply(self.draws(arrays, windows, data_key))


def _axis_rotmat(angle, axis: int):
    """Rotations (B, 3, 3) by angle (B,) about coordinate axis `axis` (`np_rotations._axis_rotmat`)."""
    c, s = jnp.cos(angle), jnp.sin(angle)
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    R = jnp.zeros((*angle.shape, 3, 3), jnp.float32).at[..., axis, axis].set(1.0)
    R = R.at[..., i, i].set(c).at[..., j, j].set(c)
    return R.at[..., i, j].set(-s).at[..., j, i].set(s)


class PrefetchedBatches:
    """The loop's batch iterator on the device feed: each `next` returns the device batch of
    the next window batch of `windows` (a grain iterator) and first dispatches the batch after
    it, so the device computes that one while the step trains on this one (measured on a 2-core
    CPU, `lafan` B=32: +2 ms over the step alone, against +4-5 ms with the batch built inside
    the step's program). The batch function is one program throughout, so a resumed run gets
    bit-identical batches.

    get_state / set_state are the window iterator's, at the batch last returned (not the one
    prefetched), as a checkpoint needs them."""

    def __init__(self, windows, make_batch, put=lambda w: w):
        self._it, self._make, self._put = windows, make_batch, put
        self._ahead = None  # (batch dispatched ahead, the iterator state after its windows)
        self._state = windows.get_state()

    def _dispatch(self):
        batch = self._make(self._put(next(self._it)))
        return batch, self._it.get_state()

    def __iter__(self):
        return self

    def __next__(self) -> dict:
        batch, self._state = self._ahead if self._ahead is not None else self._dispatch()
        self._ahead = self._dispatch()
        return batch

    def get_state(self):
        return self._state

    def set_state(self, state) -> None:
        self._it.set_state(state)
        self._ahead, self._state = None, state


def batch_fn(feed: DeviceFeed, arrays: dict, data_key):
    """jit of windows -> `feed.batch(arrays, windows, data_key)`, the store and key bound as
    arguments (not as constants of the program)."""
    from posebert_jax.training.exported import PersistentJit

    def batch(arrays, windows, key_data):  # raw key data: a plain array `jax.export` can take
        return feed.batch(arrays, windows, jax.random.wrap_key_data(key_data))
    f = PersistentJit(batch, static=feed.draw_signature(), name="device_batch")
    key_data = jax.random.key_data(data_key)
    return lambda windows: f(arrays, windows, key_data)


def describe(feed: DeviceFeed | None) -> dict[str, Any]:
    """The feed, for the run's records."""
    if feed is None:
        return {"feed": "host"}
    return {"feed": "device", "windows": len(feed),
            "store_mb": round((feed.arrays["rot6d"].nbytes + feed.arrays["root"].nbytes) / 2**20, 1)}
