"""Exploratory probe (not registered, 2026-12-24): can the pose net learn the target's motion with the depth frozen?

``python benchmarks/pose_warmup_probe.py --tables DIR --steps N --spacing K --output RUN``

``DIR`` is a ``paper_tables.py --preset cpu`` output folder (its foundation 0 and target). The probe builds the
``no_lighting_adapted`` row of the cpu table (the measured starts, the lighting modules off) on pairs ``K`` frames
apart, holds the DepthNet at its warm start (``--depth-start``: no depth parameter trains, only the Pose-Intrinsics
net does; the run committed in ``results/ssl_diagnostics_basin.json`` came from an earlier form that froze the
DepthNet's tensors by hand: DV-LoRA's phase switch at step 52 made its u, v trainable, but with B still at its zero
start they change nothing the DepthNet outputs), trains ``N`` steps in pieces of ``N / 6`` (each resuming the last,
as ``experiment.train_with_curve`` does), and after each measures the pose net's motion against the truth on the target's validation split (``testbed.motion_direction``: the translation's cosine
with the true one and the rotation, on pairs 1 and 6 frames apart) beside the learned translation / depth. It answers
whether a pose warm-up before the joint training could bring the pose net to the motion (with the exact depth it
does, in 1000-1500 steps: ``results/ssl_diagnostics_basin.json``). Writes ``RUN.json``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any, Optional

import numpy as np
import testbed

import experiment
from endodac_recipe.foundation import read_foundation
from endodac_recipe.training import TrainResult, train
from experiment import PRESETS, ROWS


def main(argv: Optional[list[str]] = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tables", type=Path, required=True)
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--spacing", type=int, default=1)
    parser.add_argument("--output", type=Path, required=True, help="the probe's run folder (RUN.json beside it)")
    args = parser.parse_args(argv)
    preset = PRESETS["cpu"]
    foundation = read_foundation(args.tables / "foundation")
    target = args.tables / "target"
    row = {**ROWS["no_lighting_adapted"], "frame_ids": [0, -args.spacing, args.spacing]}
    # the DepthNet held at its warm start for the whole probe (--depth-start; one step more than the probe runs)
    config = experiment.row_config(row, preset, foundation, target, args.output, 0).with_options(
        max_steps=args.steps + 1, depth_start=args.steps, log_every=50, checkpoint_every=10**6
    )
    adjacent, tables = replace(preset, target=replace(preset.target, spacing=1)), preset
    result: dict[str, Any] = {"steps": args.steps, "frame_ids": list(config.data.frame_ids), "curve": []}
    started = time.perf_counter()

    def probe(step: int, run: TrainResult) -> None:
        recent = run.curves["motion"][-50:]
        result["curve"].append({
            "step": step,
            "spacing_1": testbed.motion_direction(run.system.pose, target, adjacent),
            "spacing_6": testbed.motion_direction(run.system.pose, target, tables),
            "translation_over_depth": float(np.mean(recent)) if recent else None,
            "seconds": time.perf_counter() - started,
        })  # fmt: skip
        print(json.dumps(result["curve"][-1]), flush=True)

    probe(0, experiment.start_only(config))  # a checkpoint at step 0; each piece below resumes the last
    every = max(1, args.steps // 6)
    for stop in [*range(every, args.steps, every), args.steps]:
        probe(stop, train(experiment.resumed(config), stop_after=stop, quiet=True))
    result["true_translation_over_depth"] = {
        "spacing_1": testbed.true_motion_ratio(target, adjacent),
        "spacing_6": testbed.true_motion_ratio(target, tables),
    }
    args.output.with_suffix(".json").write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
