"""Test-wide settings: tests run jitted on the CPU, where XLA compile time dominates tiny shapes.

Compiled programs go to a persistent cache the test run owns (.pytest_cache/d/xla), so a second
run reads them instead of compiling. Most modules skip most XLA optimisation passes (compiling,
not running, is what tiny configs cost); the modules in OPTIMISED test the optimised programs
that training and export run.
"""
import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=1")

import jax  # noqa: E402
import pytest  # noqa: E402

OPTIMISED = frozenset({"test_train.py", "test_layers.py", "test_export.py", "test_official.py",
                       "test_onnx_export.py", "test_precision.py"})

jax.config.update("jax_disable_most_optimizations", True)


def pytest_configure(config):
    from posebert_jax.training.compile_cache import ENV, enable_compile_cache
    if getattr(config, "cache", None) is not None:  # `-p no:cacheprovider`: the user's cache dir, as the CLI does
        os.environ.setdefault(ENV, str(config.cache.mkdir("xla")))
    # Exported to os.environ: the CLI, sweep and multi-process tests' children share it.
    enable_compile_cache(min_compile_secs=0.1)


def pytest_collection_modifyitems(config, items):
    """The optimised modules first (stable otherwise): each worker switches the flag at most
    twice, and their long compiles start early instead of leaving a worker idle at the end."""
    items.sort(key=lambda item: item.path.name not in OPTIMISED)


@pytest.fixture(autouse=True, scope="module")
def _xla_optimisation(request):
    """The flag is read when a program is compiled, and jit's in-memory caches do not key on it:
    switching it drops them, so no program compiled under the other setting is reused (the
    persistent cache keys on it through the compile options). The bf16 probe's cached verdict
    was timed under the old setting too."""
    disable = request.path.name not in OPTIMISED
    if jax.config.read("jax_disable_most_optimizations") != disable:
        from posebert_jax.training.precision import bf16_is_faster
        jax.clear_caches()
        bf16_is_faster.cache_clear()
        jax.config.update("jax_disable_most_optimizations", disable)
    yield
