"""Test-wide settings: tests run jitted on the CPU, where XLA compile time dominates tiny shapes."""
import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=1")

import jax  # noqa: E402

# Tiny configs: compiling, not running, is what costs; skip most XLA optimisation passes.
jax.config.update("jax_disable_most_optimizations", True)
