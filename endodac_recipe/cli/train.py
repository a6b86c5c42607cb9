"""``python -m endodac_recipe.train``: train EndoDAC, then evaluate and export the adapter.

With no arguments it uses the quickstart preset: the built-in synthetic endoscopy data (generated on first
use) with a small ViT-S DepthNet at 96×128, about 3 minutes on a 2-core CPU; it evaluates on the synthetic test
split and exports the adapter. ``--preset paper`` starts from the paper's settings instead (the default for
other data and with ``--config``). ``--config run.yaml`` and one flag per option override the preset; the
resolved config is saved as ``<output-dir>/config.yaml``. Multi-process: ``accelerate launch --num_processes 2
-m endodac_recipe.train ...`` (the batch is split across processes).
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
from pathlib import Path
from typing import Optional, Sequence

from endodac_recipe.cli import command_line, command_parser, storage_failures_end_cleanly
from endodac_recipe.config import (
    PRESET_SUMMARIES,
    PRESETS,
    RANDOM_WEIGHTS_NOTE,
    TrainConfig,
    add_config_arguments,
    resolve_arguments,
)

#: How the command is called when run as a module (``endodac train`` passes its own name).
PROG = "python -m endodac_recipe.train"


def build_parser(prog: str = PROG) -> argparse.ArgumentParser:
    parser = command_parser(prog, __doc__)
    parser.add_argument(
        "--preset",
        choices=list(PRESETS),
        help="Where the options start: quickstart (synthetic data, ViT-S, 60 steps) or paper (the paper's settings). "
        "Default: quickstart for synthetic data without --config, else paper.",
    )
    parser.add_argument("--config", help="YAML file of options (over the preset; flags given here override it).")
    add_config_arguments(parser)
    return parser


def run(config: TrainConfig, command: Optional[str] = None, quiet: bool = False) -> dict[str, Path]:
    """Train, then (main process only) evaluate and export. Returns the paths it wrote.

    Evaluation and export take the networks just trained, in memory, not a reload of the last checkpoint
    (which holds the same tensors); the model card takes the evaluation report, not the file it wrote.
    """
    from accelerate import PartialState

    from endodac_recipe.trainer import train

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


def _evaluate_after_training(trained, written: dict[str, Path]) -> Optional[str]:
    """Evaluate the networks in memory on the run's evaluation data; returns the report's Markdown."""
    from endodac_recipe.data_kinds import DEPTH_EVAL_KINDS
    from endodac_recipe.evaluation import evaluate_model
    from endodac_recipe.loaded_model import model_of_run
    from endodac_recipe.training_data import evaluation_data_path, evaluation_kind

    config, root = trained.config, trained.run.root
    kind = evaluation_kind(config)
    if kind not in DEPTH_EVAL_KINDS:
        print(f"no evaluation: --data {kind} has no ground truth (pass --eval-data {'|'.join(DEPTH_EVAL_KINDS)}).")
        return None
    path = evaluation_data_path(config, kind)
    if path is None:
        print(f"no evaluation: --eval-data {kind} needs --eval-data-path.")
        return None
    report = evaluate_model(
        model_of_run(trained.system, config, root),
        kind,
        path,
        root,
        label=root.name,
        meta={"run": str(root)},
        notes=() if config.model.weights else (RANDOM_WEIGHTS_NOTE,),
    )
    print(report.markdown)
    written["metrics"] = report.json_path
    written["metrics_md"] = report.markdown_path
    return report.markdown


def _export_after_training(
    trained, written: dict[str, Path], evaluation: Optional[str], command: Optional[str]
) -> None:
    """The run's own export, regenerated (after --resume too): built aside, then swapped in."""
    from endodac_recipe.exports import export_run, print_sizes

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


@storage_failures_end_cleanly
def main(argv: Optional[Sequence[str]] = None, prog: str = PROG) -> int:
    parser = build_parser(prog)
    args = parser.parse_args(argv)
    try:
        config, preset = resolve_arguments(args)
    except (ValueError, FileNotFoundError) as error:
        parser.error(str(error))
    if os.environ.get("RANK", "0") == "0":  # one line, not one per process
        print(_preset_line(preset))
    command = command_line(prog, argv)
    from endodac_recipe.trainer import TrainingDivergedError

    try:
        run(config, command=command)
    except (TrainingDivergedError, FileExistsError, FileNotFoundError, ValueError) as error:
        # Bad input and a diverged run end with the message, not a traceback (DataError is a ValueError).
        print(f"error: {error}", file=sys.stderr)
        return 2
    return 0


def _preset_line(preset: str) -> str:
    if preset == "resume":
        return "options: the run's own (config.yaml), with the flags given here"
    return f"preset {preset}: {PRESET_SUMMARIES[preset]} (--preset {'|'.join(PRESETS)}; --config and flags override it)"


if __name__ == "__main__":
    sys.exit(main())
