#!/usr/bin/env bash
# The GPU check (issue 22): on a machine with a CUDA GPU, in under 10 minutes,
#   1. the tests marked `cuda` (tests/test_cuda.py),
#   2. the depth benchmark at 640x512 and 1600x1200, GPU vs CPU: the network stages alone
#      (fp32 and bf16 autocast, with the bf16 depth difference) and the default preset's
#      per-view call (gate, stride, NCC refinement),
#   3. a 3-minute training smoke run on the GPU (synthetic scenes rendered first),
# each step's JSON and log written to OUT_DIR/gpu_check/ and packed into OUT_DIR/gpu_check.tar.gz
# (plus OUT_DIR/status.txt: one line per step, its exit status and seconds). A step that fails
# is recorded and the next one runs.
#
#   benchmarks/gpu_check.sh OUT_DIR          (from anywhere; PYTHON=... picks the interpreter)
#
# It needs torch with CUDA, numpy, opencv, click and rich; pycolmap and open3d are not needed
# (tests that need them skip). It imports raymvs_cli from this checkout (PYTHONPATH).
set -uo pipefail
OUT=${1:?usage: benchmarks/gpu_check.sh OUT_DIR}
ROOT=$(cd "$(dirname "$0")/.." && pwd)
mkdir -p "$OUT/gpu_check"
TOP=$(cd "$OUT" && pwd)
OUT="$TOP/gpu_check"
if [ -z "${PYTHON:-}" ]; then
    if [ -x "$ROOT/.venv/bin/python" ]; then PYTHON="$ROOT/.venv/bin/python"; else PYTHON=python3; fi
fi
export PYTHONPATH="$ROOT${PYTHONPATH:+:$PYTHONPATH}"
cd "$ROOT"
STATUS="$TOP/status.txt"
: > "$STATUS"

step() {  # step NAME TIMEOUT_S COMMAND...: run, log, record the exit status
    local name=$1 limit=$2
    shift 2
    local t0=$SECONDS
    timeout "$limit" "$@" > "$OUT/$name.log" 2>&1
    local rc=$?
    echo "$name rc=$rc $((SECONDS - t0))s" >> "$STATUS"
    tail -n 25 "$OUT/$name.log"
}

nvidia-smi > "$OUT/nvidia-smi.txt" 2>&1
"$PYTHON" - > "$OUT/environment.json" <<'EOF'
import json, os, platform, torch
print(json.dumps({
    "torch": torch.__version__, "cuda": torch.version.cuda,
    "gpu": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
    "cpu_count": os.cpu_count(), "python": platform.python_version(),
}, indent=1))
EOF
cat "$OUT/environment.json"

SIZES=${SIZES:-640x512,1600x1200}
step cuda_tests 150 "$PYTHON" -m pytest -q -m cuda tests/test_cuda.py -p no:cacheprovider
step depth_gpu_fp32 90 "$PYTHON" benchmarks/bench_depth.py --device cuda --sizes $SIZES \
    --repeat 3 --ray-chunk 65536 --out "$OUT/depth_gpu_fp32.json"
step depth_gpu_bf16 90 "$PYTHON" benchmarks/bench_depth.py --device cuda --sizes $SIZES \
    --repeat 3 --ray-chunk 65536 --bf16 --out "$OUT/depth_gpu_bf16.json"
step depth_gpu_default 90 "$PYTHON" benchmarks/bench_depth.py --device cuda --sizes $SIZES \
    --repeat 3 --preset default --threads 0 --out "$OUT/depth_gpu_default.json"
step depth_cpu_default 150 "$PYTHON" benchmarks/bench_depth.py --device cpu --sizes $SIZES \
    --repeat 1 --preset default --threads 0 --out "$OUT/depth_cpu_default.json"
# training: render a few small scenes, then train on the GPU; stopped (like Ctrl-C, which saves
# a checkpoint and exits 130) after 3 minutes if it has not finished its steps by then
step train_smoke 240 timeout --signal=INT 180 "$PYTHON" -m raymvs_cli.cli -q train \
    --dataset synthetic --generate 6 --device cuda --precision bf16 --epochs 10 \
    --steps-per-epoch 100 --out "$OUT/train_run"
cp "$OUT/train_run/log.csv" "$OUT/train_log.csv" 2>/dev/null
rm -rf "$OUT/train_run"  # checkpoints and scenes are large; the log is kept
cp "$STATUS" "$OUT/"
tar -C "$TOP" -czf "$TOP/gpu_check.tar.gz" gpu_check && rm -rf "$OUT"
echo "--- status"; cat "$STATUS"
