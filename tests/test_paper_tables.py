"""The paper-tables benchmark: its expectations on given rows, and end to end at its smoke size (slow: the
whole pipeline, every row, in a few minutes on 2 CPU cores; the issue's bound is 6 minutes)."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from recipe_fixtures import load_benchmark

ROOT = Path(__file__).resolve().parents[1]


def _paper_tables():
    return load_benchmark("paper_tables")


def test_the_warm_up_is_a_fixed_share_of_the_budget_so_u_and_v_train():
    tables = _paper_tables()
    preset = tables.PRESETS["cpu"]
    assert preset.warmup_share == 0.13 and tables.warmup_steps(preset) == 52  # 13 % of 400: u, v train 348 steps
    assert tables.warmup_steps(tables.replace(preset, steps=1000)) == 130
    # without a share, the paper's 5000 steps, capped by the budget
    paper = tables.replace(preset, warmup_share=None)
    assert (
        tables.warmup_steps(paper) == preset.steps and tables.warmup_steps(tables.replace(paper, steps=12_000)) == 5000
    )


def _smoke(out: Path, *flags: str, timeout: int = 600) -> subprocess.CompletedProcess:
    """``paper_tables.py --preset smoke --output OUT FLAGS...`` in a new interpreter; its stderr shown on failure."""
    command = [sys.executable, str(ROOT / "benchmarks" / "paper_tables.py"), "--preset", "smoke", "--output", str(out)]
    result = subprocess.run([*command, *flags], timeout=timeout, capture_output=True, text=True)
    assert result.returncode == 0, result.stderr[-3000:]
    return result


@pytest.mark.slow
def test_smoke_preset_decides_every_ordering_with_an_interval(tmp_path):
    out = tmp_path / "tables"
    _smoke(out, timeout=900)
    result = json.loads((out / "paper_tables.json").read_text())
    tables = _paper_tables()
    assert result["preset"] == "smoke" and result["machine"] and result["minutes"] > 0
    assert [row["variant"] for row in result["rows"]] == list(tables.VARIANTS)
    assert result["warmup_share"] == pytest.approx(1 / 3) and result["warmup_steps"] == 1
    rows = {row["variant"]: row for row in result["rows"]}
    for row in result["rows"]:
        for protocol in ("median_scaled", "aligned"):
            for key in ("abs_rel", "sq_rel", "rmse", "a1"):
                assert math.isfinite(row[protocol][key]), (row["variant"], protocol, key)
            assert math.isfinite(row["val"][protocol])
    for variant in ("endodac_adapted", "endodac_published", "full_adapted", "lora_adapted"):
        assert math.isfinite(rows[variant]["ate"]) and rows[variant]["trainable_params"] > 0
    assert rows["oracle"]["ate"] is None and rows["oracle"]["intrinsics_error_pct"] is None  # nothing was learned
    assert set(rows["endodac_adapted"]["intrinsics_error_pct"]) == {"fx", "fy", "cx", "cy"}
    assert rows["full_adapted"]["trainable_params"] > 10 * rows["endodac_adapted"]["trainable_params"]
    assert rows["convneck_adapted"]["trainable_params"] < rows["endodac_adapted"]["trainable_params"]
    # every run's record: per test sequence, the validation curve from step 0, the options it trained with
    record = json.loads((out / "rows" / "endodac_adapted-f0-s0-3steps.json").read_text())
    sequences = record["per_sequence"]["aligned"]
    assert len(sequences) == 4 and all(set(v) == {"abs_rel", "sq_rel", "rmse", "a1"} for v in sequences.values())
    mean = sum(v["abs_rel"] for v in sequences.values()) / 4  # the split's mean is over frames, sequences alike
    assert mean == pytest.approx(record["test"]["aligned"]["abs_rel"], rel=0.1)
    assert [p["step"] for p in record["curve"]["val"]] == [0, 2, 3] and record["options"]["decoder_init"] == (
        "depth-anything"
    )
    assert json.loads((out / "rows" / "endodac_published-f0-s0-3steps.json").read_text())["options"][
        "decoder_init"
    ] == ("random")
    # the orderings: each with its rows, protocol, metric, difference, interval and verdict
    entries = result["expectations"]
    assert {(e["better"], e["worse"]) for e in entries} >= {
        ("endodac_adapted", "zero_shot"), ("endodac_adapted", "endodac_adapted_step0"),
        ("endodac_adapted", "full_adapted"), ("endodac_adapted", "endodac_published"),
        ("endodac_adapted", "lora_adapted"), ("endodac_adapted", "dvlora_adapted"),
    }  # fmt: skip
    for e in entries:
        assert set(e) >= {"better", "worse", "protocol", "metric", "difference", "ci95", "holds"}
        low, high = e["ci95"]
        assert low <= e["difference"] <= high and e["holds"] == (low > 0)
    assert result["full_learning_rate"]["chosen"] in tables.FULL_LEARNING_RATES
    assert set(result["time_to_beat_zero_shot_minutes"]) == {"endodac_adapted-f0-s0-3steps"}
    markdown = (out / "paper_tables.md").read_text()
    assert "| `endodac_adapted` |" in markdown and "95 % interval" in markdown and "Time to beat zero-shot" in markdown
    png = (out / "paper_tables.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000
    # A second call reuses every finished part (foundation, data, runs) instead of training again.
    again = _smoke(out, timeout=300)
    reused = {r["variant"]: r for r in json.loads((out / "paper_tables.json").read_text())["rows"]}
    assert reused["endodac_adapted"]["median_scaled"] == rows["endodac_adapted"]["median_scaled"]
    assert "foundation depth" not in again.stderr


def _assert_close(stated, recomputed, where: str = "") -> None:
    """``stated`` equals ``recomputed`` key by key and item by item, floats to 1e-9 (another numpy may sum in
    another order)."""
    if isinstance(stated, dict):
        assert isinstance(recomputed, dict) and stated.keys() == recomputed.keys(), where
        for key in stated:
            _assert_close(stated[key], recomputed[key], f"{where}.{key}")
    elif isinstance(stated, (list, tuple)):
        assert isinstance(recomputed, (list, tuple)) and len(stated) == len(recomputed), where
        for i, (a, b) in enumerate(zip(stated, recomputed)):
            _assert_close(a, b, f"{where}[{i}]")
    elif isinstance(stated, float) and not isinstance(recomputed, bool):
        assert recomputed == pytest.approx(stated, rel=1e-9, abs=1e-12), where
    else:
        assert stated == recomputed, where


def _committed_runs(tables) -> dict[str, list[dict]]:
    """The committed cpu table's runs, read from ``benchmarks/results/paper_tables_cpu_rows/`` as ``run_variant``
    reads them from ``DIR/rows/`` (each record with its variant, foundation, seed and name)."""
    preset, folder = tables.PRESETS["cpu"], ROOT / "benchmarks" / "results" / "paper_tables_cpu_rows"
    runs = {}
    for variant in tables.VARIANTS:
        runs[variant] = []
        for f, s in tables.grid(variant, preset):
            name = tables.run_name(variant, f, s, preset)
            record = json.loads((folder / f"{name}.json").read_text())
            runs[variant].append({**record, "variant": variant, "foundation": f, "seed": s, "name": name})
    return runs


def test_the_committed_cpu_table_is_what_its_committed_rows_give():
    """``benchmarks/results/paper_tables.json``: every registered row ran at the registered budget; its rows,
    orderings, intrinsics check and times to beat zero-shot are recomputed from the committed row files; each
    ordering's mean difference is recomputed by hand (per sequence, cell by cell) and holds exactly when its
    interval excludes 0."""
    tables = _paper_tables()
    preset = tables.PRESETS["cpu"]
    result = json.loads((ROOT / "benchmarks" / "results" / "paper_tables.json").read_text())
    assert result["preset"] == "cpu" and result["registered"] == preset.registered
    assert result["steps"] == 400 and result["warmup_steps"] == 52
    runs = _committed_runs(tables)
    for variant, records in runs.items():
        expected = (
            1 if variant == "constant" else 2 if variant == "zero_shot" else 4 if variant in tables.COMPARED else 2
        )
        assert len(records) == expected, variant
        for record in records:
            if variant in tables.TRAINED:
                assert (record["steps"], record["warmup_steps"]) == (400, 52), record["name"]
                assert record["curve"]["val"][-1]["step"] == 400  # the last checkpoint is the one scored
    # full's rate scan, from its own row files: the lowest mean of the two validation Abs Rel wins; the winning
    # rate's run on the first foundation and seed repeats the scan's run (all but its timing)
    folder = ROOT / "benchmarks" / "results" / "paper_tables_cpu_rows"
    trials = {}
    for lr in tables.FULL_LEARNING_RATES:
        record = json.loads((folder / f"full_adapted-lr{lr:g}-f0-s0-400steps.json").read_text())
        trials[f"{lr:g}"] = float(np.mean([record["val"][p] for p in tables.PROTOCOLS]))
    full_lr = result["full_learning_rate"]
    assert full_lr["trials_val_abs_rel_mean"] == pytest.approx(trials, rel=1e-12) and full_lr["chosen"] == 2e-6
    assert min(trials, key=trials.get) == "2e-06"
    scan = json.loads((folder / "full_adapted-lr2e-06-f0-s0-400steps.json").read_text())
    run = json.loads((folder / "full_adapted-f0-s0-400steps.json").read_text())
    for record in (scan, run):
        record.pop("train_minutes"), record["curve"].pop("seconds")
    assert scan == run
    assert all((r["lr"], r["options"]["decoder_lr"]) == (2e-6, 2e-8) for r in runs["full_adapted"])
    for variant in ("endodac_adapted", "endodac_published"):  # each row with its starts
        starts = tables.experiment.ADAPTED if variant == "endodac_adapted" else tables.experiment.PAPER_STARTS
        assert all(r["options"][k] == starts[k] for r in runs[variant] for k in starts if k != "decoder_lr"), variant
    _assert_close(result["rows"], [tables.summarise(v, r) for v, r in runs.items()])
    _assert_close(result["expectations"], tables.decide(runs))
    _assert_close(result["intrinsics"], tables.intrinsics_check({r["variant"]: r for r in result["rows"]}))
    times = tables.times_to_beat(runs)
    _assert_close(result["time_to_beat_zero_shot_steps"], {k: (v["steps"] if v else None) for k, v in times.items()})
    _assert_close(
        result["time_to_beat_zero_shot_minutes"], {k: (v["minutes"] if v else None) for k, v in times.items()}
    )
    for entry in result["expectations"]:
        higher_better = entry["metric"] == "a1"
        cells = []
        for worse in runs[entry["worse"]]:
            for better in runs[entry["better"]]:
                if better["foundation"] != worse["foundation"] and None not in (
                    better["foundation"],
                    worse["foundation"],
                ):
                    continue
                if better["seed"] != worse["seed"] and None not in (better["seed"], worse["seed"]):
                    continue
                for sequence, scores in worse["per_sequence"][entry["protocol"]].items():
                    gap = scores[entry["metric"]] - better["per_sequence"][entry["protocol"]][sequence][entry["metric"]]
                    cells.append(-gap if higher_better else gap)
        assert entry["difference"] == pytest.approx(float(np.mean(cells)), rel=1e-9), entry
        low, high = entry["ci95"]
        assert low <= entry["difference"] <= high and entry["holds"] == (low > 0)
