#!/usr/bin/env bash
# The GPU benchmark, one command of at most ~9 minutes on a machine with an NVIDIA GPU; record its figures
# in benchmarks/README.md with the card's name (printed first), the date and this command. It installs
# nothing (such machines may reach no package registry): the machine's own python, with torch, timm, peft,
# transformers, accelerate and safetensors installed, runs the tree with PYTHONPATH=. It prints the versions it found and refuses (exit 3) if peft's version
# is outside the bound in pyproject.toml: DV-LoRA plugs into PEFT internals tested on that minor only.
#
#   benchmarks/run_gpu.sh                 # on the GPU machine: cuda, bf16, the paper's sizes
#   DEVICE=cpu TINY=1 benchmarks/run_gpu.sh   # the same script on a CPU with tiny sizes (its test)
#
# Writes $OUT/gpu_benchmarks.md (OUT defaults to benchmarks/out) and prints the same on stdout.
set -euo pipefail
cd "$(dirname "$0")/.."
# the tree first; a PYTHONPATH given by the caller (e.g. /tmp/site of carried wheels) stays after it
export PYTHONPATH=".${PYTHONPATH:+:$PYTHONPATH}" PYTHONUNBUFFERED=1
PY=${PYTHON:-python3}
DEVICE=${DEVICE:-cuda}
OUT=${OUT:-benchmarks/out}
mkdir -p "$OUT"
REPORT="$OUT/gpu_benchmarks.md"

"$PY" - <<'EOF'
import sys, tomllib
from importlib.metadata import PackageNotFoundError, version

from packaging.requirements import Requirement

deps = {Requirement(d).name: Requirement(d) for d in tomllib.load(open("pyproject.toml", "rb"))["project"]["dependencies"]}
found = {}
for name in ("torch", "timm", "peft", "transformers", "accelerate", "safetensors"):
    try:
        found[name] = version(name)
    except PackageNotFoundError:
        found[name] = None
print("versions: " + ", ".join(f"{k} {v or 'MISSING'}" for k, v in found.items()))
missing = [k for k, v in found.items() if v is None]
if missing:
    print(f"refusing to run: {', '.join(missing)} not installed in this python ({sys.executable}); "
          "put wheels of them on PYTHONPATH or use another python (PYTHON=...)", file=sys.stderr)
    sys.exit(3)
if not deps["peft"].specifier.contains(found["peft"], prereleases=True):
    print(f"refusing to run: peft {found['peft']} is outside pyproject.toml's bound peft{deps['peft'].specifier}; "
          "DV-LoRA is tested on that minor only: put a matching peft on PYTHONPATH",
          file=sys.stderr)
    sys.exit(3)
import torch
print(f"python {sys.version.split()[0]} at {sys.executable}; cuda available: {torch.cuda.is_available()}"
      + (f" ({torch.cuda.get_device_name()})" if torch.cuda.is_available() else ""))
EOF

if [[ "$DEVICE" == cuda ]]; then
  nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader || true
fi

if [[ "${TINY:-0}" == 1 ]]; then
  DEPTH=(--encoders vits --size 56 84 --rounds 1 --warmup 0); BIG=2
  ADAPTER=(--size 56 84 --repeats 1 --warmup 0); STEP=(--config tiny --repeats 1 --warmup 0)
else
  DEPTH=(--encoders vits vitb --size 224 280 --rounds 30 --warmup 5); BIG=64
  ADAPTER=(--repeats 30 --warmup 5); STEP=(--config paper --repeats 10 --warmup 2)
fi

{
  echo "# GPU benchmarks ($(date -u +%F), device $DEVICE)"
  echo
  echo "## DepthNet merged vs Depth Anything zero-shot, bf16, batch 1 (latency, ms per frame)"
  echo '```'
  "$PY" benchmarks/depthnet_speed.py --device "$DEVICE" --dtype bf16 --batch 1 "${DEPTH[@]}"
  echo '```'
  echo
  echo "## Same, batch $BIG (throughput: frames/s = $BIG × 1000 / ms)"
  echo '```'
  "$PY" benchmarks/depthnet_speed.py --device "$DEVICE" --dtype bf16 --batch "$BIG" "${DEPTH[@]}"
  echo '```'
  echo
  echo "## DV-LoRA vs PEFT LoRA training step, bf16"
  echo '```'
  "$PY" benchmarks/adapter_overhead.py --device "$DEVICE" --dtype bf16 "${ADAPTER[@]}"
  echo '```'
  echo
  echo "## Full training step, bf16 vs fp32"
  "$PY" benchmarks/train_step.py --device "$DEVICE" --dtype bf16 --compare-dtypes --variants default "${STEP[@]}"
} 2>&1 | tee "$REPORT"
echo "wrote $REPORT"
