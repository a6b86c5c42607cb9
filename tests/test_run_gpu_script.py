"""benchmarks/run_gpu.sh: its CPU path runs end to end with tiny sizes; a peft outside the bound is refused."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
SCRIPT = ROOT / "benchmarks" / "run_gpu.sh"


def _run(tmp_path: Path, **env: str) -> subprocess.CompletedProcess:
    full = {
        **os.environ,
        "PYTHON": sys.executable,
        "DEVICE": "cpu",
        "OUT": str(tmp_path / "out"),
        "OMP_NUM_THREADS": "1",
        **env,
    }
    return subprocess.run(["bash", str(SCRIPT)], capture_output=True, text=True, env=full, timeout=1500)


def test_refuses_a_peft_minor_outside_the_bound(tmp_path: Path) -> None:
    fake = tmp_path / "site" / "peft-0.21.0.dist-info"
    fake.mkdir(parents=True)
    (fake / "METADATA").write_text("Metadata-Version: 2.1\nName: peft\nVersion: 0.21.0\n")
    result = _run(tmp_path, PYTHONPATH=str(tmp_path / "site"))
    # The tree comes first on PYTHONPATH but holds no peft metadata, so the fake one is what is found.
    assert result.returncode == 3, result.stdout + result.stderr
    assert "peft 0.21.0 is outside pyproject.toml's bound" in result.stderr
    assert not (tmp_path / "out" / "gpu_benchmarks.md").exists()


@pytest.mark.slow
def test_cpu_path_runs_with_tiny_sizes(tmp_path: Path) -> None:
    result = _run(tmp_path, TINY="1")
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    report = (tmp_path / "out" / "gpu_benchmarks.md").read_text()
    assert "versions: torch" in result.stdout
    for section in ("batch 1 (latency", "Same, batch 2", "DV-LoRA vs PEFT LoRA", "Full training step, bf16 vs fp32"):
        assert section in report
    assert "| default: batched frames, layout by size, fused AdamW | " in report and "| default, fp32 | " in report
    assert "ratio DV-LoRA r=4, lora phase / PEFT LoRA" in report
