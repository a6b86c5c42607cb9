#!/usr/bin/env bash
# The GPU benchmark, one command on a machine with an NVIDIA GPU: `bash benchmarks/run_gpu.sh`. Record its
# figures in benchmarks/README.md with the card's name (printed first), the date and this command. Installs
# the project into a fresh venv first if needed.
set -euo pipefail
cd "$(dirname "$0")/.."
python3 -m venv .bench-venv >/dev/null 2>&1 || true
. .bench-venv/bin/activate
pip install -q -e . >/dev/null
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader || true
python benchmarks/adapter_overhead.py --device cuda --repeats 30 --warmup 5
