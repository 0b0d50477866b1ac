"""The official PyTorch checkpoint layout: a twin module built from that layout's names, shapes
and (out, in) weights generates the state dict; import it, run both, export ours back."""
import json

import numpy as np
import pytest
from export_fixtures import jit_forward, perturbed_model, random_inputs

from posebert_jax.inference import export as ex
from posebert_jax.inference import numpy_forward as npf
from posebert_jax.inference import official
from posebert_jax.config.presets import model_preset
from posebert_jax.config.sections import PoseBERTConfig

torch = pytest.importorskip("torch", reason="torch is the optional `official` extra")
nn = torch.nn


# --------------------------------------------------------------------- the twin (facts only)
class _Norm(nn.Module):
    """LayerNorm `norm` then the wrapped module `fn` (the official modules sit under .fn)."""

    def __init__(self, dim, fn):
        super().__init__()
        self.norm, self.fn = nn.LayerNorm(dim), fn


class _Attn(nn.Module):
    def __init__(self, dim, heads, dim_head):
        super().__init__()
        self.heads, self.dim_head = heads, dim_head
        self.to_qkv = nn.Linear(dim, 3 * heads * dim_head, bias=False)
        self.to_out = nn.Sequential(nn.Linear(heads * dim_head, dim), nn.Dropout(0.0))

    def forward(self, x, visible):
        B, T, _ = x.shape
        q, k, v = self.to_qkv(x).view(B, T, 3, self.heads, self.dim_head).unbind(2)
        logits = torch.einsum("bqhd,bkhd->bhqk", q, k) * self.dim_head ** -0.5
        logits = logits.masked_fill(~visible[:, None, None, :], -torch.finfo(logits.dtype).max)
        out = torch.einsum("bhqk,bkhd->bqhd", logits.softmax(-1), v).reshape(B, T, -1)
        return self.to_out(out)


def _mlp(n_in, hidden, n_out, final_dropout):
    layers = [nn.Linear(n_in, hidden), nn.GELU(), nn.Dropout(0.0), nn.Linear(hidden, n_out)]
    return nn.Sequential(*(layers + [nn.Dropout(0.0)] if final_dropout else layers))


class _MLP(nn.Module):
    def __init__(self, n_in, hidden, n_out, final_dropout):
        super().__init__()
        self.net = _mlp(n_in, hidden, n_out, final_dropout)


class _Decoder(nn.Module):
    def __init__(self, dim, depth, heads, dim_head, mlp, out, shared):
        super().__init__()
        self.layers = nn.ModuleList()
        for i in range(depth):
            reg = (self.layers[0][2] if shared and i else
                   _Norm(dim, _MLP(dim + out, mlp, out, final_dropout=False)))
            self.layers.append(nn.ModuleList([
                _Norm(dim, _Attn(dim, heads, dim_head)),
                _Norm(dim, _MLP(dim, mlp, dim, final_dropout=True)), reg]))


class _PE(nn.Module):
    def __init__(self, dim):
        super().__init__()
        self.pe = nn.Parameter(torch.randn(1, 1024, dim))


class OfficialTwin(nn.Module):
    """Module names and shapes of the official PoseBERT; forward on the flattened 6D input."""

    def __init__(self, in_dim, joints, dim, depth, heads, dim_head, mlp, shared, init_pose):
        super().__init__()
        self.pos = _PE(dim)
        self.emb = nn.Linear(in_dim, dim)
        self.mask_token = nn.Parameter(torch.randn(1, 1, dim))
        self.decoder = _Decoder(dim, depth, heads, dim_head, mlp, joints * 6, shared)
        self.register_buffer("init_pose", torch.as_tensor(init_pose).reshape(1, 1, -1))

    def forward(self, x, visible):
        B, T, _ = x.shape
        m = visible.float()[..., None]
        h = self.emb(x) * m + self.mask_token * (1 - m)
        h = h + self.pos.pe[:, :T]
        y = self.init_pose.expand(B, T, -1)
        for attn, ff, reg in self.decoder.layers:
            h = h + attn.fn(attn.norm(h), visible)
            h = h + ff.fn.net(ff.norm(h))
            y = y + reg.fn.net(torch.cat([reg.norm(h), y], -1))
        cols = y.reshape(B, T, -1, 3, 2)
        b1 = torch.nn.functional.normalize(cols[..., 0], dim=-1)
        a2 = cols[..., 1]
        b2 = torch.nn.functional.normalize(a2 - (b1 * a2).sum(-1, keepdim=True) * b1, dim=-1)
        return torch.stack([b1, b2, torch.cross(b1, b2, dim=-1)], -1)


def _twin(shared=True, seed=0, in_dim=24 * 6, joints=24, dim=32, depth=3, heads=2, dim_head=16,
          mlp=48):
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    from posebert_jax.maths.np_rotations import rotmat_to_sixd, rotvec_to_rotmat
    init = rotmat_to_sixd(rotvec_to_rotmat(0.3 * rng.normal(size=(joints, 3)))).reshape(-1)
    twin = OfficialTwin(in_dim, joints, dim, depth, heads, dim_head, mlp, shared,
                        init.astype(np.float32)).eval()
    with torch.no_grad():  # move the near-zero-init regressor output off zero
        for p in twin.parameters():
            p.add_(0.02 * torch.randn_like(p))
    return twin


def _state(twin):
    return {k: v.detach().numpy().copy() for k, v in twin.state_dict().items()}


def _twin_forward(twin, x, mask):
    with torch.no_grad():
        return twin(torch.from_numpy(np.nan_to_num(x)), torch.from_numpy(mask)).numpy()


# --------------------------------------------------------------------- tests
@pytest.mark.parametrize("shared", [True, False])
def test_import_official_state_dict_matches_the_twin(tmp_path, shared):
    twin = _twin(shared=shared)
    sd = _state(twin)
    assert "decoder.layers.2.2.fn.net.3.weight" in sd and sd["emb.weight"].shape == (32, 144)
    path = tmp_path / "posebert.pt"
    torch.save({"model_state_dict": twin.state_dict(), "epoch": 3}, path)
    from posebert_jax.cli import main
    assert main(["import-official", str(path), "--out", str(tmp_path / "w.npz"),
                 "--heads", "2"]) == 0
    model, config = ex.load_export(tmp_path / "w.npz")
    cfg = model.cfg
    assert (cfg.dim, cfg.depth, cfg.num_heads, cfg.head_dim, cfg.mlp_dim, cfg.num_joints,
            cfg.share_regressor, cfg.max_len) == (32, 3, 2, 16, 48, 24, shared, 1024)
    x, mask = random_inputs(cfg, 4, 16, seed=1)
    want = _twin_forward(twin, x, mask)
    got = np.asarray(jit_forward(model)(x, mask)["rotmats"])
    assert ex.max_relative_error(got, want) <= 1e-5
    got_np = npf.numpy_forward(npf.load_weights(tmp_path / "w.npz"), x, mask)["rotmats"]
    assert ex.max_relative_error(got_np, want) <= 1e-5


def test_export_ours_to_official_loads_strictly_into_the_twin(tmp_path):
    cfg = model_preset("smpl", dim=32, depth=2, num_heads=2, head_dim=16, mlp_dim=48,
                       mean_pose=tuple(np.tile([1.0, 0.0, 0.0, 1.0, 0.0, 0.0], 24) * 0.9))
    model = perturbed_model(cfg, seed=3)
    out = official.write_official(model, tmp_path / "ours.pt")
    ck = torch.load(out, weights_only=True)
    twin = _twin(depth=2)
    twin.load_state_dict(ck["model_state_dict"], strict=True)    # names and shapes all match
    assert {k: tuple(v.shape) for k, v in ck["model_state_dict"].items()} == \
           {k: tuple(v.shape) for k, v in twin.state_dict().items()}
    x, mask = random_inputs(cfg, 3, 16, seed=2)
    want = np.asarray(jit_forward(model)(x, mask)["rotmats"])
    assert ex.max_relative_error(_twin_forward(twin, x, mask), want) <= 1e-5
    # and back: official -> ours is the identity on our arrays
    arrays, config = official.from_official_state(official.read_official(out), heads=2)
    mine, _ = ex.make_export(model)
    assert set(arrays) == set(mine)
    for k in mine:
        np.testing.assert_array_equal(arrays[k], mine[k])
    saved = json.loads(ck["posebert_jax"]["config_json"])["model"]
    assert PoseBERTConfig.from_dict(saved) == cfg


def test_incompatible_models_are_refused_naming_the_options(tmp_path):
    model = perturbed_model(model_preset("tiny", init_from="input", start_filter=3,
                                         max_len=1024))
    with pytest.raises(ex.ExportError, match=r"model.init_from='input'.*model.start_filter=3"):
        official.write_official(model, tmp_path / "x.pt")
    with pytest.raises(ex.ExportError, match="model.max_len=64"):
        official.write_official(perturbed_model(model_preset("tiny")), tmp_path / "y.pt")
    assert list(tmp_path.iterdir()) == []


def test_bad_official_state_dicts_are_refused(tmp_path):
    sd = _state(_twin())
    bad = dict(sd)
    bad["decoder.layers.1.1.fn.net.0.weight"] = np.zeros((48, 31), np.float32)
    with pytest.raises(ex.ExportError, match=r"'decoder.layers.1.1.fn.net.0.weight' has shape "
                                             r"\(48, 31\), expected \(48, 32\)"):
        official.from_official_state(bad, heads=2)
    bad = dict(sd)
    del bad["decoder.layers.2.0.fn.to_out.0.bias"]
    with pytest.raises(ex.ExportError, match=r"'decoder.layers.2.0.fn.to_out.0.bias' is missing"):
        official.from_official_state(bad, heads=2)
    with pytest.raises(ex.ExportError, match=r"unexpected key 'decoder.extra'"):
        official.from_official_state(dict(sd, **{"decoder.extra": np.ones(3)}), heads=2)
    with pytest.raises(ex.ExportError, match="not divisible into 5 heads"):
        official.from_official_state(sd, heads=5)
    p = tmp_path / "junk.pt"
    p.write_bytes(b"junk")
    from posebert_jax.cli import main
    assert main(["import-official", str(p), "--out", str(tmp_path / "w.npz")]) == 2
    assert not (tmp_path / "w.npz").exists()
