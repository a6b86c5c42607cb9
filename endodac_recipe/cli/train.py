"""``python -m endodac_recipe.train``: train EndoDAC, then evaluate and export the adapter.

With no arguments it uses the quickstart preset: the built-in synthetic endoscopy data (generated on first
use) with a small ViT-S DepthNet at 96×128, about 3 minutes on a 2-core CPU; it evaluates on the synthetic test
split and exports the adapter. Other data and ``--config`` start from ``--preset adapted``: the paper's sizes with
the starts measured to train on the synthetic testbed (docs/fidelity.md); ``--preset paper`` is the paper's settings
exactly. ``--config run.yaml`` and one flag per option override the preset; the
resolved config is saved as ``<output-dir>/config.yaml``. Multi-process: ``accelerate launch --num_processes 2
-m endodac_recipe.train ...`` (the batch is split across processes).
"""

from __future__ import annotations

import argparse
import os
import sys
from typing import Optional, Sequence

from endodac_recipe.cli import command_line, command_parser, storage_failures_end_cleanly
from endodac_recipe.config import (
    PRESET_SUMMARIES,
    PRESETS,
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
        help="Where the options start: quickstart (synthetic data, ViT-S, 60 steps), adapted (the paper's sizes with "
        "the measured starts) or paper (the paper's settings exactly). Both but paper start from the measured "
        "starts (temporal pose pairs, pose x 0.01, appearance flow from zero; with --weights, warm decoders at lr / "
        "100). Default: "
        "quickstart for synthetic data without --config, else adapted.",
    )
    parser.add_argument("--config", help="YAML file of options (over the preset; flags given here override it).")
    add_config_arguments(parser)
    return parser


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
    from endodac_recipe.pipeline import train_evaluate_export
    from endodac_recipe.training import TrainingDivergedError

    try:
        train_evaluate_export(config, command=command, preset=preset)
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
