#!/usr/bin/env bash
# The full-size DINO-WM-shaped model on one GPU: seconds per episode at bA for fp32, fp16, and fp16 with
# the predictor through torch.compile (Inductor; one warning line and eager where it cannot compile),
# 10 episodes each after a one-episode warm-up, random weights (timing only; the success rate means
# nothing). For comparison with the original study's 45 s per episode on an M4 laptop.
#
#   benchmarks/gpu_dinowm.sh [--episodes N] [--json]
#
# Needs a CUDA build of torch and a visible GPU; without one it stops with one line saying so.
# Takes a few minutes (model build and two warm-ups included).
set -euo pipefail
cd "$(dirname "$0")/.."
PY="${PYTHON:-.venv/bin/python}"
[ -x "$PY" ] || PY=python3
"$PY" - <<'PYEOF'
import sys, torch
if not torch.cuda.is_available():
    sys.exit(f"no CUDA device visible to torch {torch.__version__} (cuda build: {torch.version.cuda}); nothing to measure")
print(f"GPU: {torch.cuda.get_device_name(0)}, torch {torch.__version__}, CUDA {torch.version.cuda}")
PYEOF
exec timeout "${MBQ_GPU_BENCH_TIMEOUT:-900}" "$PY" -m mbq bench --device cuda --model dinowm "$@"
