#!/usr/bin/env bash
# The GPU check: the paper-size registration (network part) and a translation-stage training step on CUDA,
# beside the same on this machine's CPU, in one run. Under 10 minutes on one H100 with 16 cores.
#   bash benchmarks/gpu.sh            (from the repository root, in the installed environment)
# The tests never need a GPU; this script is run by hand where one is lent.
set -euo pipefail
cd "$(dirname "$0")/.."
if ! python -c "import torch, sys; sys.exit(0 if torch.cuda.is_available() else 1)"; then
    echo "gpu.sh: torch sees no CUDA device; run it on a GPU machine (the CPU figures: python benchmarks/device_step.py --device cpu)" >&2
    exit 2
fi
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader || true
python benchmarks/device_step.py --device cuda --presets paper shipped --repeats 5
# The CPU beside it: fewer repeats (a paper-size training step takes a minute or more on a CPU).
timeout 420 python benchmarks/device_step.py --device cpu --presets paper shipped --repeats 1 \
    || echo "gpu.sh: the CPU run stopped after 420 s (the CUDA figures above stand)"
