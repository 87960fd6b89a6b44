#!/usr/bin/env bash
# The GPU check in one call on a CUDA machine: the GPU test tier, then `taichi-bone-bench --arch cuda`
# in float64 (its precision group runs the same 40-year case in float32 and reports the error), a float32 pass of
# the kernel rows, the SciPy/NumPy baselines (they run on the CPU), and the end-to-end rows last. Each stage has its
# own time limit so that the whole fits a 10-minute limit (about 9.5 minutes at most); a stage that fails or runs out of time does not
# stop the next, and every benchmark stage rewrites its report after each group, so a killed stage keeps what it
# finished. Exit status 0 when every stage passed; 0 with a message on a machine without an NVIDIA GPU.
#
#   scripts/bench_gpu.sh [OUT_DIR]                 default results/bench_gpu; PYTHON=... picks the interpreter
#   BENCH_GPU_ARCH=cpu scripts/bench_gpu.sh DIR    dry run of the same stages on the CPU (quick benchmarks)
#   BENCH_GPU_ONLY=GROUP ...                        every benchmark stage runs only GROUP (the test of the stages)
#
# On a machine without taichi_bone (a bare GPU machine that cannot reach the network): the wheels in
# .whl/ (BENCH_GPU_WHEELS=... for another folder; for that machine's Python 3.12: taichi 1.7.4 and dill) are
# installed into /tmp/site with the project from this checkout, offline. docs/benchmarks.md (GPU) gives the call.
#
# Writes OUT_DIR/tests.log, OUT_DIR/f64/bench.{json,txt}, OUT_DIR/f32/bench.{json,txt} and
# OUT_DIR/baselines/bench.{json,txt}, OUT_DIR/e2e/bench.{json,txt}: 9 files, one folder down.
set -uo pipefail
cd "$(dirname "$0")/.."
ROOT=$PWD
OUT=${1:-results/bench_gpu}
mkdir -p "$OUT" && OUT=$(cd "$OUT" && pwd)
ARCH=${BENCH_GPU_ARCH:-cuda}
WHEELS=${BENCH_GPU_WHEELS:-$ROOT/.whl}
if [[ -n "${PYTHON:-}" ]]; then PY=$PYTHON
elif [[ -x .venv/bin/python ]]; then PY=.venv/bin/python
else PY=python3; fi
[[ "$PY" == */* && "$PY" != /* ]] && PY=$ROOT/$PY        # the stages run from / (below)
export PYTHONUNBUFFERED=1 TI_SKIP_VERSION_CHECK=ON MPLBACKEND=Agg

if [[ "$ARCH" == cuda ]] && ! { command -v nvidia-smi >/dev/null 2>&1 && nvidia-smi -L >/dev/null 2>&1; }; then
  echo "bench_gpu: no NVIDIA GPU found (nvidia-smi); skipping the CUDA benchmark." >&2
  exit 0
fi
[[ "$ARCH" == cuda ]] && nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader

# --- the package: installed already, or from the wheels and this checkout, offline -------------------------------
# (run from / so that the checkout's taichi_bone/ folder, which lacks kernels/, cannot shadow the installed package)
importable() { (cd / && "$PY" -c "import taichi_bone.kernels.cells" >/dev/null 2>&1); }
if ! importable; then
  echo "bench_gpu: installing taichi_bone into /tmp/site (wheels from $WHEELS)"
  export PYTHONPATH=/tmp/site${PYTHONPATH:+:$PYTHONPATH}
  if ! (cd / && "$PY" -c "import taichi" >/dev/null 2>&1); then
    "$PY" -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target /tmp/site \
      --find-links "$WHEELS" taichi==1.7.4 dill || { echo "bench_gpu: no taichi wheel for $PY in $WHEELS" >&2; exit 1; }
  fi
  "$PY" -m pip install -q --no-index --no-deps --no-build-isolation --no-compile --no-cache-dir --target /tmp/site \
    "$ROOT" || { echo "bench_gpu: could not install the project" >&2; exit 1; }
  importable || { echo "bench_gpu: taichi_bone still not importable" >&2; exit 1; }
fi

if [[ "$ARCH" == cuda ]] && ! (cd / && "$PY" - <<'PY'
import sys
from taichi_bone import runtime
try:
    info = runtime.init(arch="cuda")
except Exception as exc:   # BadInput when CUDA is not usable by Taichi
    print(f"bench_gpu: Taichi cannot use CUDA here ({exc}); skipping.", file=sys.stderr)
    sys.exit(1)
print(f"bench_gpu: Taichi runs on {info.arch}", file=sys.stderr)
PY
); then
  exit 0
fi

status=0
stage() {   # stage NAME LIMIT_S COMMAND...: run with a time limit; a failure is reported and remembered
  local name=$1 limit=$2; shift 2
  local t0=$SECONDS
  echo "bench_gpu: stage $name (limit ${limit} s)"
  timeout --kill-after=10 "$limit" "$@"
  local rc=$?
  echo "bench_gpu: stage $name exit $rc after $((SECONDS - t0)) s"
  [[ $rc -eq 0 ]] || status=1
}
QUICK=()
[[ "$ARCH" == cuda ]] || QUICK=(--quick)
BENCH=("$PY" "$ROOT/scripts/bench.py" --arch "$ARCH" "${QUICK[@]}")
only() { echo "${BENCH_GPU_ONLY:-$1}"; }   # a stage's groups, or the one group a test of the stages asks for

# 1. the GPU test tier (on the CPU dry run every test skips cleanly)
stage tests 90 bash -c "set -o pipefail; cd / && TAICHI_BONE_TEST_ARCH=$ARCH '$PY' -m pytest -q -m gpu -p no:cacheprovider \
  '$ROOT/tests/test_gpu.py' 2>&1 | tee '$OUT/tests.log'"
# 2. float64: everything but the CPU baselines
stage f64 240 "${BENCH[@]}" --precision f64 --only "$(only sim,precision,grid,calibration,kernel,peak)" --out "$OUT/f64"
# 3. float32: the 40-year run, its error against float64, the kernel throughput
stage f32 75 "${BENCH[@]}" --precision f32 --only "$(only sim,precision,kernel)" --out "$OUT/f32"
# 4. the NumPy and SciPy baselines against the CUDA kernel (the baselines themselves run on the CPU)
stage baselines 75 "${BENCH[@]}" --precision f64 --only "$(only baselines)" --out "$OUT/baselines"
# 5. end to end: a worker's start-up and the README main job / the fine-grid run as fresh processes on the GPU
stage e2e 90 "${BENCH[@]}" --precision f64 --only "$(only startup,e2e)" --out "$OUT/e2e"

echo "bench_gpu: results in $OUT (tests.log, f64/, f32/, baselines/, e2e/); exit $status"
exit $status
