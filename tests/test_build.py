"""`build_model` creates the parameters in one jitted program, with the values the eager
constructor gives for the same seed, bit for bit, and advances the Rngs as it does."""
import dataclasses

import jax
import numpy as np
import pytest
from flax import nnx

from posebert_jax.config.loading import load_config
from posebert_jax.models.build import ARCHITECTURES, build_model


def _model_config(name):
    if name == "bigru":
        return dataclasses.replace(load_config("tiny").model, arch="bigru")
    return load_config(name).model


@pytest.fixture(params=[True, False], ids=["optimised", "unoptimised"])
def xla_optimised(request):
    """Training runs optimised programs, most tests unoptimised ones: equal under both. jit's
    in-memory caches do not key on the flag, hence the clears."""
    before = jax.config.read("jax_disable_most_optimizations")
    jax.clear_caches()
    jax.config.update("jax_disable_most_optimizations", not request.param)
    yield request.param
    jax.clear_caches()
    jax.config.update("jax_disable_most_optimizations", before)


@pytest.mark.parametrize("name", ["lafan", "smpl", "tiny", "bigru"])
def test_parameters_equal_the_eager_constructors(name, xla_optimised):
    if not xla_optimised and name != "tiny":
        pytest.skip("one unoptimised case is enough: the suite's own setting")
    cfg = _model_config(name)
    rngs_jit, rngs_eager = nnx.Rngs(7), nnx.Rngs(7)
    built = build_model(cfg, rngs_jit)
    eager = ARCHITECTURES[cfg.arch](cfg, rngs=rngs_eager)  # today's build: op by op
    assert type(built) is type(eager) is ARCHITECTURES[cfg.arch]
    got = jax.tree_util.tree_leaves_with_path(nnx.state(built, nnx.Param))
    want = jax.tree_util.tree_leaves_with_path(nnx.state(eager, nnx.Param))
    assert [p for p, _ in got] == [p for p, _ in want] and len(got) > 10
    for (path, a), (_, b) in zip(got, want):
        assert a.dtype == b.dtype and a.shape == b.shape, jax.tree_util.keystr(path)
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b),
                                      err_msg=jax.tree_util.keystr(path))
    # the same Rngs state afterwards: a caller drawing more keys gets the eager draws
    assert jax.random.key_data(rngs_jit.params()).tolist() == \
        jax.random.key_data(rngs_eager.params()).tolist()
    # and the model is what the constructor would have built: its outputs are the eager one's
    x = np.random.default_rng(0).normal(size=(2, 8, cfg.input_dim)).astype(np.float32)
    mask = np.ones((2, 8), bool)
    out_a, out_b = built(x, mask), eager(x, mask)
    np.testing.assert_array_equal(np.asarray(out_a["rotmats"]), np.asarray(out_b["rotmats"]))



def test_one_program_builds_the_model():
    """What a start pays: each program lowered (and compiled or read from the cache) once."""
    cfg = _model_config("smpl")
    rngs = nnx.Rngs(0)
    lowered = []

    def listen(name, secs, **kw):
        if name == "/jax/core/compile/jaxpr_to_mlir_module_duration":
            lowered.append(name)
    jax.monitoring.register_event_duration_secs_listener(listen)
    try:
        jax.clear_caches()
        build_model(cfg, rngs)
    finally:
        jax.monitoring.unregister_event_duration_listener(listen)
    assert len(lowered) == 1


@pytest.mark.parametrize("name", ["tiny", "bigru"])
def test_initial_params_are_built_once_then_loaded(name, tmp_path, monkeypatch, caplog):
    """`training.train.initial_params`: build_model's graph and values, bit for bit; the
    constructor runs once, when its program is exported: a later call (a later process) loads
    the values, a new seed runs the loaded program, a damaged values entry is computed again."""
    from posebert_jax.training.train import initial_params
    cfg = _model_config(name)
    want_graph, want = nnx.split(build_model(cfg, nnx.Rngs(7)), nnx.Param)
    cls, calls = ARCHITECTURES[cfg.arch], []
    init = cls.__init__
    monkeypatch.setattr(cls, "__init__", lambda self, *a, **k: (calls.append(1),
                                                               init(self, *a, **k))[1])

    def same(params, ref):
        got, ref = jax.tree.leaves(params), jax.tree.leaves(ref)
        assert len(got) == len(ref) > 5
        return all(np.array_equal(np.asarray(a), np.asarray(b)) and a.dtype == b.dtype
                   for a, b in zip(got, ref))
    for _ in range(2):  # exported (traced once) and its values kept, then the values loaded
        graph, params = initial_params(cfg, 7, folder=tmp_path)
        assert len(calls) == 1 and graph == want_graph and same(params, want)
        assert all(isinstance(x, jax.Array) for x in jax.tree.leaves(params))
    assert len(list(tmp_path.glob(f"init_{cfg.arch}-*.exported"))) == 1
    (values,) = tmp_path.glob(f"init_{cfg.arch}_values-*.values")
    # another seed: the same program (not traced again), other values
    _, other = initial_params(cfg, 8, folder=tmp_path)
    assert len(calls) == 1 and not same(other, want)
    assert len(list(tmp_path.glob("*.values"))) == 2
    values.write_bytes(values.read_bytes()[:100])  # damaged: computed again, with a warning
    graph, params = initial_params(cfg, 7, folder=tmp_path)
    assert graph == want_graph and same(params, want) and "unreadable persisted values" in caplog.text
    caplog.clear()
    assert same(initial_params(cfg, 7, folder=tmp_path)[1], want)  # and written again
    assert "unreadable" not in caplog.text
