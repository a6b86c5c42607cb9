"""Train a run, then (main process only) evaluate it and export its adapter: what ``endodac train`` runs.

The evaluation and the export take the networks just trained, in memory, with the description training wrote
(the model's input and output, the intrinsics it measured); the export is built in a staging folder beside the
run's ``export/`` and swapped in, so a failed export (a full disk) leaves the previous one whole.
"""

from __future__ import annotations

import json
import shutil
import tempfile
from pathlib import Path
from typing import Optional

from accelerate import PartialState

from endodac_recipe.artifacts import export_run, model_of_run, print_sizes
from endodac_recipe.atomic_files import write_text_atomic
from endodac_recipe.config import RANDOM_WEIGHTS_NOTE, STARTS_SUMMARIES, TrainConfig, starts_of
from endodac_recipe.evaluation import TRAINING_FLAGS, NoEvaluationData, evaluation_data, score_model
from endodac_recipe.run_folder import RunFolder, TrainedRun
from endodac_recipe.training import train


def train_evaluate_export(
    config: TrainConfig, command: Optional[str] = None, quiet: bool = False, preset: Optional[str] = None
) -> dict[str, Path]:
    """Train, then (main process only) evaluate and export. Returns the paths it wrote.

    Evaluation and export take the networks just trained, in memory, not a reload of the last checkpoint
    (which holds the same tensors); the model card takes the evaluation report, not the file it wrote.
    ``preset``: the preset the options started from (``endodac train --preset``), written into
    ``training_summary.json``; ``"resume"`` (the run's own options), or no preset on a resumed run, keeps the name
    the run's summary has.
    """
    if preset == "resume" or (preset is None and config.run.resume):  # read before training rewrites the summary
        previous = _summary(RunFolder(Path(config.run.output_dir))).get("preset")
        preset = previous or (UNRECORDED_PRESET if preset == "resume" else None)
    result = train(config, quiet=quiet)
    trained = result.trained
    folder = trained.folder
    written: dict[str, Path] = {
        "run": folder.root,
        "config": folder.config,
        "checkpoint": folder.checkpoint,
        "tensorboard": folder.tensorboard,
    }
    if not PartialState().is_main_process:
        return written
    if preset is not None:
        # The trainer sees options, not where they came from: the preset's name joins its summary here.
        write_text_atomic(folder.summary, json.dumps({**_summary(folder), "preset": preset}, indent=2))
    print(
        f"trained {result.steps} steps in {result.seconds:.0f} s; phase {result.phase}; photometric loss "
        f"{result.photometric_start:.4f} -> {result.photometric_end:.4f}"
    )
    print(f"starts: {STARTS_SUMMARIES[starts_of(config)]}")
    if not config.model.weights:
        print(RANDOM_WEIGHTS_NOTE)
    if trained.description.intrinsics_verdict is not None:
        print(f"learned intrinsics: {trained.description.intrinsics_verdict.text}")
    evaluation = _evaluate_after_training(trained, config, written) if config.run.evaluate else None
    if config.run.export:
        _export_after_training(trained, written, evaluation, command)
    print("\nwhere everything went:")
    for name, path in written.items():
        print(f"  {name:12s} {path}")
    return written


#: The summary's ``preset`` of a resumed run whose first part wrote no summary (killed before its end, or started
#: before the preset was recorded): its options are its ``config.yaml``; ``starts`` says which starts they are.
UNRECORDED_PRESET = "resume (the first part's preset was not recorded; the options are the run's config.yaml)"


def _summary(folder: RunFolder) -> dict:
    return json.loads(folder.summary.read_text()) if folder.summary.is_file() else {}


def _evaluate_after_training(trained: TrainedRun, config: TrainConfig, written: dict[str, Path]) -> Optional[str]:
    """Evaluate the networks in memory on the run's evaluation data; returns the report's Markdown."""
    try:
        kind, path = evaluation_data(config.data, flags=TRAINING_FLAGS)
    except NoEvaluationData as reason:
        print(f"no evaluation: {reason}")
        return None
    root = trained.folder.root
    report = score_model(model_of_run(trained), kind, path, root, label=root.name, meta={"run": str(root)})
    print(report.markdown)
    written["metrics"] = report.json_path
    written["metrics_md"] = report.markdown_path
    return report.markdown


def _export_after_training(
    trained: TrainedRun, written: dict[str, Path], evaluation: Optional[str], command: Optional[str]
) -> None:
    """The run's own export, regenerated (after --resume too): built aside, then swapped in."""
    folder = trained.folder
    # A staging folder left by a killed run is removed first.
    for stale in folder.root.glob(".export-*"):
        shutil.rmtree(stale, ignore_errors=True)
    staging = Path(tempfile.mkdtemp(prefix=".export-", dir=folder.root))
    try:
        export_run(trained, staging, merge=False, evaluation=evaluation, command=command)
    except BaseException:  # a failed export (a full disk) leaves no half folder behind, and the old export stays
        shutil.rmtree(staging, ignore_errors=True)
        raise
    if folder.export.exists():
        shutil.rmtree(folder.export)
    staging.rename(folder.export)
    written["export"] = folder.export
    print(f"exported the adapter to {written['export']}:")
    print_sizes(written["export"])
