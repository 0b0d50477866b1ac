"""posebert_jax.__init__ keeps freed heap memory (glibc): a jitted program's large temporary is
not page-faulted in again on every call. Checked in fresh interpreters, with the setting off as
the control."""
import os
import platform
import subprocess
import sys

import pytest

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux")
                                or platform.libc_ver()[0] != "glibc", reason="glibc malloc only")

PROBE = r"""
import resource
import posebert_jax
import jax, jax.numpy as jnp
# the gradient of a chain of 8 (2048, 512) layers: its residuals are ~70 MB of temporaries per
# call, which XLA allocates as one block; 1 MB of output
def loss(w, x):
    for i in range(8):
        x = jnp.tanh(x @ w + i)
    return jnp.sum(x)
f = jax.jit(jax.grad(loss))
w, x = jnp.full((512, 512), 0.01, jnp.float32), jnp.ones((2048, 512), jnp.float32)
for _ in range(3):
    jax.block_until_ready(f(w, x))
r0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(5):
    jax.block_until_ready(f(w, x))
print(posebert_jax.KEEP_HEAP, (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - r0) / 5)
"""


def _faults_per_call(keep: str) -> tuple[bool, float]:
    env = dict(os.environ, POSEBERT_JAX_KEEP_HEAP=keep, JAX_PLATFORMS="cpu")
    out = subprocess.run([sys.executable, "-c", PROBE], env=env, capture_output=True, text=True,
                         check=True).stdout.split()
    return out[0] == "True", float(out[1])


def test_freed_temporaries_are_reused_not_faulted_in_again():
    on, faults_on = _faults_per_call("1")
    off, faults_off = _faults_per_call("0")
    assert on and not off
    # off: the block is mapped afresh every call (thousands of pages); on: (almost) nothing
    assert faults_off > 5000, faults_off
    # (on 2+ cores a run sometimes still faults ~15% of the block in: XLA's worker threads
    # grow the shared heap's top once more; 1 core measured 0 faults)
    assert faults_on < 0.3 * faults_off, (faults_on, faults_off)
