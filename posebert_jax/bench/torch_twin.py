"""A PyTorch twin of PoseBERT's train step, for the benchmark (`posebert-jax bench`).

Built from the same `PoseBERTConfig` and run config: the same architecture (pre-LN blocks,
masked-key attention, exact-erf GELU, the shared iterative regressor, start filter, roughness
gate, noise conditioning), the same loss (rotation + optional FK joint positions, root at the
origin), the same optimizer (Adam, `fused=True`, global-norm clipping, the same learning-rate
schedule). `load_jax_params` copies our parameters in, so a test can check that both forwards
agree on the same weights: the speed comparison is then between two implementations of one
model, not two models. torch is imported lazily (optional extra `bench`).

Written as a performance-minded torch user would: attention through
`F.scaled_dot_product_attention`, the start filter one depthwise conv1d, the FK of the position
loss one batched matmul per depth of the tree, fused Adam, foreach clipping; `compile=True` puts
forward and loss through `torch.compile`.

Not covered (the benchmark's presets do not use them; a clear error instead):
predict_translation, the bi-GRU arch.
"""
from __future__ import annotations

import math

import numpy as np

from posebert_jax.maths.kinematics import tree_levels

__all__ = ["TorchPoseBERT", "TorchTrainStep", "load_jax_params"]

_FILE = "posebert_jax/bench/torch_twin.py"


def _torch():
    try:
        import torch
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError(f"{_FILE}: needs torch (pip install 'posebert-jax[bench]')") from e
    return torch


def _identity_sixd(J):
    return np.tile(np.array([1.0, 0.0, 0.0, 1.0, 0.0, 0.0], np.float32), J)


def _build_module_classes():
    torch = _torch()
    nn = torch.nn
    F = torch.nn.functional

    class Attention(nn.Module):
        def __init__(self, dim, heads, head_dim, p):
            super().__init__()
            self.h, self.dh, self.p = heads, head_dim, p
            self.to_qkv = nn.Linear(dim, 3 * heads * head_dim, bias=False)
            self.to_out = nn.Linear(heads * head_dim, dim)

        def forward(self, x, key_mask):
            B, T, _ = x.shape
            qkv = self.to_qkv(x).view(B, T, 3, self.h, self.dh).permute(2, 0, 3, 1, 4)
            q, k, v = qkv[0], qkv[1], qkv[2]                                  # (B, H, T, Dh)
            # an additive mask at the dtype's lowest value, not a boolean one: a window with no
            # visible frame attends uniformly, as ours does, instead of giving NaN
            bias = torch.where(key_mask, 0.0, torch.finfo(q.dtype).min).to(q.dtype)[:, None, None, :]
            out = F.scaled_dot_product_attention(q, k, v, attn_mask=bias)
            out = out.transpose(1, 2).reshape(B, T, -1)
            return F.dropout(self.to_out(out), self.p, self.training)

    class FeedForward(nn.Module):
        def __init__(self, dim, hidden, p):
            super().__init__()
            self.fc1, self.fc2, self.p = nn.Linear(dim, hidden), nn.Linear(hidden, dim), p

        def forward(self, x):
            h = F.dropout(F.gelu(self.fc1(x)), self.p, self.training)
            return F.dropout(self.fc2(h), self.p, self.training)

    class Block(nn.Module):
        def __init__(self, c):
            super().__init__()
            self.attn_norm = nn.LayerNorm(c.dim, eps=1e-5)
            self.attn = Attention(c.dim, c.num_heads, c.head_dim, c.dropout)
            self.ff_norm = nn.LayerNorm(c.dim, eps=1e-5)
            self.ff = FeedForward(c.dim, c.mlp_dim, c.dropout)

        def forward(self, x, key_mask):
            x = x + self.attn(self.attn_norm(x), key_mask)
            return x + self.ff(self.ff_norm(x))

    class Regressor(nn.Module):
        def __init__(self, dim, out_dim, hidden, p):
            super().__init__()
            self.norm = nn.LayerNorm(dim, eps=1e-5)
            self.fc1, self.fc2, self.p = nn.Linear(dim + out_dim, hidden), nn.Linear(hidden, out_dim), p

        def forward(self, x, y, iters):
            h = self.norm(x)
            for _ in range(iters):
                z = F.dropout(F.gelu(self.fc1(torch.cat([h, y.to(h.dtype)], -1))), self.p, self.training)
                y = y + self.fc2(z).to(y.dtype)
            return y

    return Attention, FeedForward, Block, Regressor


def _sixd_to_rotmat(torch, x):
    m = x.reshape(x.shape[:-1] + (3, 2))
    a1, a2 = m[..., 0], m[..., 1]

    def norm(v):
        return v / torch.sqrt(torch.clamp((v * v).sum(-1, keepdim=True), min=1e-12))

    b1 = norm(a1)
    b2 = norm(a2 - (b1 * a2).sum(-1, keepdim=True) * b1)
    return torch.stack([b1, b2, torch.linalg.cross(b1, b2, dim=-1)], -1)


def _roughness(torch, values, visible):
    if values.shape[1] < 3:
        return torch.full(values.shape[:1], math.log(1e-8), dtype=values.dtype, device=values.device)
    d2 = values[:, 2:] - 2.0 * values[:, 1:-1] + values[:, :-2]
    vis3 = (visible[:, 2:] & visible[:, 1:-1] & visible[:, :-2]).to(values.dtype)
    per = (d2 ** 2).mean(-1)
    return torch.log((per * vis3).sum(1) / torch.clamp(vis3.sum(1), min=1.0) + 1e-8)


def _edge_filter(torch, y, w):
    """(B, T, C) filtered along T by the k taps `w` (k odd), edges repeated: one depthwise
    conv1d (cross-correlation, like ours: tap i weighs frame t - k//2 + i)."""
    B, T, C = y.shape
    r = w.shape[0] // 2
    x = torch.nn.functional.pad(y.transpose(1, 2), (r, r), mode="replicate")       # (B, C, T+2r)
    out = torch.nn.functional.conv1d(x.reshape(B * C, 1, T + 2 * r), w.to(y.dtype).view(1, 1, -1))
    return out.view(B, C, T).transpose(1, 2)


def _fill(torch, values, visible, fallback, kind):
    """Masked frames from visible neighbours: "nearest" (ties -> earlier) or "linear"."""
    B, T, _ = values.shape
    t = torch.arange(T, device=values.device)
    if kind == "nearest":
        dist = (t[:, None] - t[None, :]).abs()
        dist = torch.where(visible[:, None, :], dist[None], torch.full_like(dist[None], T + 1))
        src = dist.argmin(-1)
        filled = torch.gather(values, 1, src[..., None].expand(-1, -1, values.shape[-1]))
    else:
        prev = torch.cummax(torch.where(visible, t, torch.full_like(t, -1)), 1).values
        nxt = torch.flip(torch.cummin(torch.flip(torch.where(visible, t, torch.full_like(t, T)), [1]), 1).values, [1])
        has_prev, has_next = prev >= 0, nxt < T
        p = torch.where(has_prev, prev, torch.where(has_next, nxt, torch.zeros_like(nxt)))
        n = torch.where(has_next, nxt, p)
        C = values.shape[-1]
        vp = torch.gather(values, 1, p[..., None].expand(-1, -1, C))
        vn = torch.gather(values, 1, n[..., None].expand(-1, -1, C))
        w = torch.where(n > p, (t - p) / torch.clamp(n - p, min=1), torch.zeros(())).to(values.dtype)
        filled = vp + w[..., None] * (vn - vp)
    any_vis = visible.any(1)[:, None, None]
    return torch.where(any_vis, filled, fallback.to(values.dtype))


def _extrapolate(torch, values, visible, lam):
    """models.signal.extrapolate_ends: frames past the last / before the first visible frame move on by
    the damped end step."""
    B, T, C = values.shape
    t = torch.arange(T, dtype=values.dtype, device=values.device)[None].expand(B, -1)
    last = torch.where(visible, t, torch.full_like(t, -1.0)).amax(1, keepdim=True)
    first = torch.where(visible, t, torch.full_like(t, float(T))).amin(1, keepdim=True)

    def at(i):
        idx = i.clamp(0, T - 1).long()[..., None].expand(-1, -1, C)
        return torch.gather(values, 1, idx)

    v_end = torch.where((last >= 1)[..., None], at(last) - at(last - 1), torch.zeros(()))
    v_start = torch.where((first <= T - 2)[..., None], at(first) - at(first + 1), torch.zeros(()))

    def reach(s):
        return (lam * (1.0 - lam ** s) / (1.0 - lam))[..., None]

    out = values + reach((t - last).clamp(min=0)) * v_end + reach((first - t).clamp(min=0)) * v_start
    return torch.where((last >= 0)[..., None], out, values)


def TorchPoseBERT(cfg):
    """nn.Module twin of `model.PoseBERT(cfg)`; forward(inputs, mask) -> dict like ours."""
    torch = _torch()
    nn = torch.nn
    _, _, Block, Regressor = _build_module_classes()
    if cfg.predict_translation or cfg.arch != "posebert":
        raise ValueError(f"{_FILE}: the twin covers PoseBERT without the translation branch")

    class Twin(nn.Module):
        def __init__(self):
            super().__init__()
            self.cfg = cfg
            self.embed = nn.Linear(cfg.input_dim, cfg.dim)
            self.mask_token = nn.Parameter(torch.randn(cfg.dim))
            if cfg.pos_encoding == "learned":
                self.pos_embedding = nn.Parameter(torch.randn(1, cfg.max_len, cfg.dim))
            self.blocks = nn.ModuleList([Block(cfg) for _ in range(cfg.depth)])
            self.regressors = nn.ModuleList([Regressor(cfg.dim, cfg.output_dim, cfg.mlp_dim, cfg.dropout)
                                             for _ in range(cfg.num_regressors)])
            if cfg.start_filter:
                k = cfg.start_filter
                self.start_filter_logits = nn.Parameter(torch.where(torch.arange(k) == k // 2, 4.5, 0.0))
                if cfg.start_filter_gate:
                    self.start_gate = nn.Parameter(torch.tensor([0.0, -2.0]))
            if cfg.noise_conditioning:
                self.noise_embed = nn.Linear(1, cfg.dim)
            if cfg.visible_gate:
                self.visible_gate = nn.Parameter(torch.tensor([2.0, -7.0]))
            mean = (np.asarray(cfg.mean_pose, np.float32) if cfg.mean_pose is not None
                    else _identity_sixd(cfg.num_joints))
            self.register_buffer("mean_pose", torch.as_tensor(mean))

        def initial_pose(self, inputs, visible, rough):
            B, T, _ = inputs.shape
            if cfg.init_from == "mean":
                return self.mean_pose.expand(B, T, -1)
            y = _fill(torch, inputs[..., :cfg.output_dim], visible, self.mean_pose, cfg.init_fill)
            if cfg.start_filter:
                filt = _edge_filter(torch, y, self.start_filter_logits.softmax(0))
                if cfg.start_filter_gate:
                    rough = _roughness(torch, y, visible) if rough is None else rough
                    g = torch.sigmoid(self.start_gate[0] * rough + self.start_gate[1])[:, None, None]
                    filt = y + g * (filt - y)
                y = filt
            if cfg.extrapolate:
                y = _extrapolate(torch, y, visible, float(cfg.extrapolate))
            return y

        def forward(self, inputs, mask):
            B, T, _ = inputs.shape
            visible = mask > 0.5
            inputs = torch.where(visible[..., None], inputs, torch.zeros((), dtype=inputs.dtype))
            x = self.embed(inputs)
            x = torch.where(visible[..., None], x, self.mask_token.to(x.dtype))
            if cfg.pos_encoding == "learned":
                x = x + self.pos_embedding[:, :T]
            elif cfg.pos_encoding == "sine":
                from posebert_jax.models.signal import sine_positional_encoding
                x = x + torch.as_tensor(sine_positional_encoding(T, cfg.dim), device=x.device)[None]
            rough = None
            if cfg.noise_conditioning:
                rough = _roughness(torch, inputs[..., :cfg.output_dim], visible)
                x = x + self.noise_embed(((rough + 9.0) / 4.0)[:, None, None])
            y = self.initial_pose(inputs, visible, rough)
            layers = []
            for l, block in enumerate(self.blocks):
                x = block(x, visible)
                if not cfg.regressor_at_end:
                    y = self.regressors[0 if cfg.share_regressor else l](x, y, cfg.regressor_iters)
                    layers.append(y)
            if cfg.regressor_at_end:
                for _ in range(cfg.regressor_iters):
                    y = self.regressors[0](x, y, 1)
                    layers.append(y)
            if cfg.visible_gate:  # model.gate_visible: visible frames pulled back to the input
                x0, vis = inputs[..., :cfg.output_dim], visible[..., None]
                d2 = x0[:, 2:] - 2.0 * x0[:, 1:-1] + x0[:, :-2]
                v3 = (visible[:, 2:] & visible[:, 1:-1] & visible[:, :-2]).to(x0.dtype)
                runs = v3.sum(1)
                per = torch.einsum("btc,bt->bc", d2 ** 2, v3) / runs.clamp(min=1.0)[:, None]
                s, c = self.visible_gate[0], self.visible_gate[1]
                g = torch.sigmoid(s * (torch.log(per + 1e-8).mean(-1) - c))
                g = torch.where(runs > 0, g, torch.ones_like(g))[:, None, None]
                layers = [torch.where(vis, x0 + g * (v - x0), v) for v in layers]
                y = layers[-1]
            rot = _sixd_to_rotmat(torch, y.float().reshape(B, T, cfg.num_joints, 6))
            return {"sixd": y, "rotmats": rot, "layers": torch.stack(layers)}

    return Twin()


def load_jax_params(twin, params) -> None:
    """Copies our parameters (an nnx.State / nested dict of arrays) into `twin` in place.

    Linear kernels (in, out) become weights (out, in); LayerNorm scale -> weight.
    """
    torch = _torch()
    from flax import nnx
    flat = {}
    pure = nnx.to_pure_dict(params) if isinstance(params, nnx.State) else params

    def walk(d, prefix):
        for k, v in d.items():
            name = f"{prefix}.{k}" if prefix else str(k)
            if isinstance(v, dict):
                walk(v, name)
            else:
                flat[name] = np.asarray(v)

    walk(pure, "")
    own = dict(twin.named_parameters())
    seen = set()
    for name, value in flat.items():
        parts = name.split(".")
        leaf = parts[-1]
        base = ".".join(parts[:-1])
        if leaf == "kernel":
            tname, value = f"{base}.weight", value.T
        elif leaf == "scale":
            tname = f"{base}.weight"
        else:
            tname = name
        if tname not in own:
            raise KeyError(f"{_FILE}: no twin parameter for {name!r} (looked for {tname!r})")
        if tuple(own[tname].shape) != value.shape:
            raise ValueError(f"{_FILE}: {name}: shape {value.shape} vs twin {tuple(own[tname].shape)}")
        with torch.no_grad():
            own[tname].copy_(torch.from_numpy(np.array(value, np.float32)))
        seen.add(tname)
    missing = sorted(set(own) - seen)
    if missing:
        raise KeyError(f"{_FILE}: twin parameters not set from ours: {missing}")


def _fk_root_at_origin(torch, rotmats, offsets, levels):
    """(..., J, 3, 3) local rotations -> (..., J, 3) positions, root at the origin: one batched
    matmul per depth of the tree (`maths.kinematics.tree_levels`), the joints of a level at once."""
    lv, parent_pos, inverse = levels
    G = [rotmats[..., list(lv[0]), :, :]]
    P = [torch.zeros(rotmats.shape[:-3] + (len(lv[0]), 3), dtype=rotmats.dtype,
                      device=rotmats.device)]
    for d in range(1, len(lv)):
        pp = list(parent_pos[d])
        Gp, Pp = G[-1][..., pp, :, :], P[-1][..., pp, :]
        P.append(Pp + (Gp @ offsets[list(lv[d])][..., None])[..., 0])
        G.append(Gp @ rotmats[..., list(lv[d]), :, :])
    return torch.cat(P, -2)[..., list(inverse), :]


class TorchTrainStep:
    """One train step of the twin: forward, the loss, backward, clip, fused Adam, lr schedule.

    step(batch) with batch a dict of torch tensors (inputs, mask, valid, target_rotmats) ->
    loss (float tensor). precision "bf16" runs the forward and backward under autocast.
    compile=True: forward and loss through `torch.compile` (the first steps pay its compile).
    device: "cpu", or "cuda" for the GPU check (batches must then be on that device).
    """

    def __init__(self, cfg, model_cfg, skeleton=None, *, precision: str = "fp32", params=None,
                 threads: int | None = None, compile: bool = False, device: str = "cpu"):
        torch = _torch()
        self.torch = torch
        self.device = device
        if threads:
            torch.set_num_threads(threads)
        torch.manual_seed(cfg.train.seed)
        self.model = TorchPoseBERT(model_cfg)
        if params is not None:
            load_jax_params(self.model, params)
        self.model.train()
        self.model.to(device)
        o, t = cfg.optim, cfg.train
        adam = torch.optim.AdamW if o.weight_decay else torch.optim.Adam  # optax.adamw / adam
        self.opt = adam(self.model.parameters(), lr=o.lr, betas=(o.b1, o.b2),
                        weight_decay=o.weight_decay, fused=True)
        self.clip = o.clip_norm
        self.cfg = cfg
        self.precision = precision
        self.masked_weight, self.position_weight = t.masked_weight, t.position_weight
        if self.position_weight and skeleton is None:
            raise ValueError(f"{_FILE}: train.position_weight > 0 needs the skeleton")
        if skeleton is not None:
            off = np.asarray(skeleton.offsets, np.float32).copy()
            off[0] = 0.0
            self.offsets = torch.as_tensor(off)
            self.levels = tree_levels(tuple(skeleton.parents))
        self.n = 0
        if device != "cpu":
            if skeleton is not None:
                self.offsets = self.offsets.to(device)
        # torch.compile (inductor) traces forward + loss once and fuses it; backward follows
        # through AOTAutograd. Needs a C++ compiler on CPU: `compile_error` says why it cannot run.
        self._forward_loss = torch.compile(self.forward_loss) if compile else self.forward_loss

    def lr(self, step: int) -> float:
        """The optax schedule of `training.step.make_optimizer`, in closed form."""
        o = self.cfg.optim
        w = o.warmup_steps
        if w and step < w:
            return o.lr * step / w
        if o.schedule == "cosine":
            total = max(o.decay_steps or self.cfg.train.steps, w + 1) - w
            frac = min(max(step - w, 0) / total, 1.0)
            end = o.lr * o.final_lr_ratio
            return end + (o.lr - end) * 0.5 * (1 + math.cos(math.pi * frac))
        return o.lr

    def loss(self, out, batch):
        torch = self.torch
        w = batch["valid"] * (1.0 + (self.masked_weight - 1.0) * (1.0 - batch["mask"]))
        sq = ((out["rotmats"] - batch["target_rotmats"]) ** 2).sum((-3, -2, -1))
        total = (w * sq).sum(-1).mean()
        if self.position_weight:
            p = _fk_root_at_origin(torch, out["rotmats"], self.offsets, self.levels)
            with torch.no_grad():
                pg = _fk_root_at_origin(torch, batch["target_rotmats"], self.offsets, self.levels)
            total = total + self.position_weight * (w * ((p - pg) ** 2).sum((-2, -1))).sum(-1).mean()
        return total

    def forward_loss(self, batch):
        """The differentiable part of the step (what `compile=True` hands to torch.compile)."""
        torch = self.torch
        with torch.autocast(self.device, dtype=torch.bfloat16, enabled=self.precision == "bf16"):
            out = self.model(batch["inputs"], batch["mask"] * batch["valid"])
        return self.loss({k: v.float() for k, v in out.items()}, batch)

    def step(self, batch):
        torch = self.torch
        for g in self.opt.param_groups:
            g["lr"] = self.lr(self.n)
        self.opt.zero_grad(set_to_none=True)
        loss = self._forward_loss(batch)
        loss.backward()
        if self.clip:
            torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.clip, foreach=True)
        self.opt.step()
        self.n += 1
        return loss.detach()
