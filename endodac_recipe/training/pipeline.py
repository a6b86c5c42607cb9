"""Train a run, then (main process only) evaluate it and export its adapter: what ``endodac train`` runs.

The evaluation and the export take the networks just trained, in memory; the export is built in a staging folder
beside the run's ``export/`` and swapped in, so a failed export (a full disk) leaves the previous one whole.
"""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path
from typing import Optional

from accelerate import PartialState

from endodac_recipe.artifacts import export_run, model_of_run, print_sizes
from endodac_recipe.config import RANDOM_WEIGHTS_NOTE, TrainConfig
from endodac_recipe.config.data_kinds import DEPTH_EVAL_KINDS
from endodac_recipe.evaluation.evaluate import evaluate_model
from endodac_recipe.training.data import evaluation_data_path, evaluation_kind
from endodac_recipe.training.run_folder import TrainedRun
from endodac_recipe.training.trainer import train


def train_evaluate_export(config: TrainConfig, command: Optional[str] = None, quiet: bool = False) -> dict[str, Path]:
    """Train, then (main process only) evaluate and export. Returns the paths it wrote.

    Evaluation and export take the networks just trained, in memory, not a reload of the last checkpoint
    (which holds the same tensors); the model card takes the evaluation report, not the file it wrote.
    """
    result = train(config, quiet=quiet)
    trained = result.trained(config)
    run_folder = trained.run
    written: dict[str, Path] = {
        "run": run_folder.root,
        "config": run_folder.config,
        "checkpoint": run_folder.checkpoint,
        "tensorboard": run_folder.tensorboard,
    }
    if not PartialState().is_main_process:
        return written
    print(
        f"trained {result.steps} steps in {result.seconds:.0f} s; phase {result.phase}; photometric loss "
        f"{result.photometric_start:.4f} -> {result.photometric_end:.4f}"
    )
    if not config.model.weights:
        print(RANDOM_WEIGHTS_NOTE)
    evaluation = _evaluate_after_training(trained, written) if config.run.evaluate else None
    if config.run.export:
        _export_after_training(trained, written, evaluation, command)
    print("\nwhere everything went:")
    for name, path in written.items():
        print(f"  {name:12s} {path}")
    return written


def _evaluate_after_training(trained: TrainedRun, written: dict[str, Path]) -> Optional[str]:
    """Evaluate the networks in memory on the run's evaluation data; returns the report's Markdown."""
    config, root = trained.config, trained.run.root
    kind = evaluation_kind(config.data)
    if kind not in DEPTH_EVAL_KINDS:
        print(f"no evaluation: --data {kind} has no ground truth (pass --eval-data {'|'.join(DEPTH_EVAL_KINDS)}).")
        return None
    path = evaluation_data_path(config.data, kind)
    if path is None:
        print(f"no evaluation: --eval-data {kind} needs --eval-data-path.")
        return None
    model = model_of_run(trained.system, config, root)
    report = evaluate_model(
        model,
        kind,
        path,
        root,
        label=root.name,
        meta={"run": str(root)},
        notes=(RANDOM_WEIGHTS_NOTE,) if model.random_weights else (),
    )
    print(report.markdown)
    written["metrics"] = report.json_path
    written["metrics_md"] = report.markdown_path
    return report.markdown


def _export_after_training(
    trained: TrainedRun, written: dict[str, Path], evaluation: Optional[str], command: Optional[str]
) -> None:
    """The run's own export, regenerated (after --resume too): built aside, then swapped in."""
    run_folder = trained.run
    # A staging folder left by a killed run is removed first.
    for stale in run_folder.root.glob(".export-*"):
        shutil.rmtree(stale, ignore_errors=True)
    staging = Path(tempfile.mkdtemp(prefix=".export-", dir=run_folder.root))
    try:
        export_run(trained, staging, merge=False, evaluation=evaluation, command=command)
    except BaseException:  # a failed export (a full disk) leaves no half folder behind, and the old export stays
        shutil.rmtree(staging, ignore_errors=True)
        raise
    if run_folder.export.exists():
        shutil.rmtree(run_folder.export)
    staging.rename(run_folder.export)
    written["export"] = run_folder.export
    print(f"exported the adapter to {written['export']}:")
    print_sizes(written["export"])
