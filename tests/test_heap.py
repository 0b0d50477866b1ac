"""common/heap.py keeps freed heap memory (glibc): a jitted program's large temporary is not
page-faulted in again on every call. Importing the library leaves the allocator alone; the
training and benchmark entry points (and POSEBERT_JAX_KEEP_HEAP=1) opt in. Checked in fresh
interpreters, with the default import as the control."""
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
for _ in range(5):
    jax.block_until_ready(f(w, x))
per_call = []
for _ in range(15):
    r0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    jax.block_until_ready(f(w, x))
    per_call.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - r0)
print(posebert_jax.KEEP_HEAP, sorted(per_call)[len(per_call) // 2])
"""


def _faults_per_call(keep: str | None) -> tuple[bool, float]:
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    env.pop("POSEBERT_JAX_KEEP_HEAP", None)
    if keep is not None:
        env["POSEBERT_JAX_KEEP_HEAP"] = keep
    out = subprocess.run([sys.executable, "-c", PROBE], env=env, capture_output=True, text=True,
                         check=True).stdout.split()
    return out[0] == "True", float(out[1])


def test_freed_temporaries_are_reused_not_faulted_in_again():
    on, faults_on = _faults_per_call("1")
    off, faults_off = _faults_per_call(None)  # a plain import: the allocator as the process had it
    assert on and not off
    # median faults of one call. off: the block is mapped afresh every call (~14,000 pages);
    # on: none. (With the setting on, an odd call on 2+ cores still faults a whole block in:
    # another thread's allocation landed where the block was and the heap's top grows once;
    # measured up to 3 calls in 40 here under load, 2 in 5 on CI, hence the median, not the mean.)
    assert faults_off > 5000, faults_off
    assert faults_on < 0.1 * faults_off, (faults_on, faults_off)


def test_the_entry_points_opt_in_and_zero_opts_out():
    code = ("import sys; from posebert_jax.common.heap import keep_freed_heap, heap_kept; "
            "r = keep_freed_heap(); print(r, heap_kept())")
    for keep, want in ((None, "True True"), ("0", "False False")):
        env = dict(os.environ)
        env.pop("POSEBERT_JAX_KEEP_HEAP", None)
        if keep is not None:
            env["POSEBERT_JAX_KEEP_HEAP"] = keep
        out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                             text=True, check=True).stdout.strip()
        assert out == want, (keep, out)
