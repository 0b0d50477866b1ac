#!/usr/bin/env bash
# The accelerator check (issue: fast training beyond the step, goal 7), under 8 minutes on a GPU:
# the smpl step at B=256 in fp32 and bf16 (ms, fraction of the chip's matmul peak measured in the
# same run), the loop's steps/s against the step's, the data path's windows/s against what the
# step consumes. Run from anywhere; installs this repo (with the bench extra) into the current
# python first. The machine may have no internet: whatever cannot be installed is printed as
# MISSING and the check goes on with what is there.
#
#   bash benchmarks/gpu_check.sh [--cpu-smoke] [--json out.json]
#
# --cpu-smoke (or POSEBERT_JAX_GPU_CHECK_CPU_SMOKE=1): tiny sizes, runs on a CPU (what the tests do).
set -u
cd "$(dirname "$0")/.." || exit 1
PY=${PYTHON:-python}
SMOKE=0
for a in "$@"; do [ "$a" = "--cpu-smoke" ] && SMOKE=1; done
[ -n "${POSEBERT_JAX_GPU_CHECK_CPU_SMOKE:-}" ] && [ "${POSEBERT_JAX_GPU_CHECK_CPU_SMOKE}" != "0" ] && SMOKE=1
LIMIT=${GPU_CHECK_TIMEOUT_S:-450}   # the check itself; the installs come first

echo "== $(date -u +%FT%TZ) $(uname -n): $($PY --version 2>&1)"
command -v nvidia-smi >/dev/null && nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader

# which of these packages are absent, in one process (finding them without importing: one
# import of jax alone takes seconds)
absent() { "$PY" -c "import importlib.util as u, sys; print(*[m for m in sys.argv[1:] if u.find_spec(m) is None])" "$@" 2>/dev/null; }

if [ "${GPU_CHECK_SKIP_INSTALL:-0}" = "1" ]; then
    echo "== install skipped (GPU_CHECK_SKIP_INSTALL=1)"
else
    # no build isolation: the build backend must not be downloaded on an offline machine
    if ! "$PY" -m pip install -q --no-build-isolation -e '.[bench]' 2>/tmp/gpu_check_pip.log; then
        echo "MISSING: pip install -e '.[bench]' failed (offline, or a dependency is absent):"
        tail -n 3 /tmp/gpu_check_pip.log
        echo "  going on with the repo on PYTHONPATH and the packages already installed"
    fi
fi
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"

for m in $(absent jax flax optax grain numpy); do echo "MISSING: python package '$m' (pip install -e .)"; done
[ -n "$(absent torch)" ] && echo "MISSING: torch (pip install -e '.[bench]'): the twin columns are left out"

if [ "$SMOKE" = "0" ]; then
    plat=$("$PY" -c "import jax; print(jax.devices()[0].platform)" 2>/dev/null || echo none)
    if [ "$plat" != "gpu" ] && [ "$plat" != "cuda" ]; then
        echo "jax platform: $plat; trying a CUDA jax: pip install 'jax[cuda12]'"
        if ! "$PY" -m pip install -q 'jax[cuda12]' 2>/tmp/gpu_check_pip_jax.log; then
            echo "MISSING: a CUDA jax (pip install 'jax[cuda12]' failed: offline?):"
            tail -n 3 /tmp/gpu_check_pip_jax.log
        fi
        plat=$("$PY" -c "import jax; print(jax.devices()[0].platform)" 2>/dev/null || echo none)
    fi
    echo "jax platform: $plat"
    "$PY" -c "import torch; print('torch', torch.__version__, 'cuda:', torch.cuda.is_available())" 2>/dev/null
fi

timeout "$LIMIT" "$PY" -m posebert_jax.bench.accelerator "$@"
rc=$?
[ $rc = 124 ] && echo "TIMEOUT: the check ran past ${LIMIT} s (GPU_CHECK_TIMEOUT_S)"
exit $rc
