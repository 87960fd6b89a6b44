#!/usr/bin/env bash
# Benchmark on a CUDA GPU machine (issue 7): the same `taichi-bone bench` with --arch cuda, in float64
# (which also runs the float32 comparison run in a subprocess) and a float32 pass of the kernel rows.
# Finishes in a few minutes; exits 0 with a message on a machine without an NVIDIA GPU.
#
#   scripts/bench_gpu.sh [OUT_DIR]        (default results/bench_gpu; PYTHON=... to pick the interpreter)
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-results/bench_gpu}
if [[ -n "${PYTHON:-}" ]]; then PY=$PYTHON
elif [[ -x .venv/bin/python ]]; then PY=.venv/bin/python
else PY=python3; fi

if ! command -v nvidia-smi >/dev/null 2>&1 || ! nvidia-smi -L >/dev/null 2>&1; then
  echo "bench_gpu: no NVIDIA GPU found (nvidia-smi); skipping the CUDA benchmark." >&2
  exit 0
fi
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee /dev/stderr >/dev/null
if ! "$PY" - <<'PY'
import os, sys
os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")
from taichi_bone import runtime
try:
    info = runtime.init(arch="cuda")
except Exception as exc:   # BadInput when CUDA is not usable by Taichi
    print(f"bench_gpu: Taichi cannot use CUDA here ({exc}); skipping.", file=sys.stderr)
    sys.exit(1)
print(f"bench_gpu: Taichi runs on {info.arch}", file=sys.stderr)
PY
then
  exit 0
fi

mkdir -p "$OUT"
# float64: every group; the precision group runs the 40-year case again in float32 (subprocess, CUDA)
timeout 900 "$PY" scripts/bench.py --arch cuda --precision f64 --out "$OUT/f64" | tee "$OUT/f64.txt"
# float32: the kernel throughput and the 40-year run (precision group compares against float64)
timeout 600 "$PY" scripts/bench.py --arch cuda --precision f32 --only sim,precision,kernel --out "$OUT/f32" \
  | tee "$OUT/f32.txt"
echo "bench_gpu: results in $OUT/f64/bench.json and $OUT/f32/bench.json"
