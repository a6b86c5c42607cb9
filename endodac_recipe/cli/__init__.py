"""The ``endodac`` command: ``endodac prepare|train|evaluate|export|infer ...``.

Every subcommand is a module of this package with ``build_parser(prog)`` and ``main(argv, prog) -> int``;
``python -m endodac_recipe.<command>`` runs the same module under its own name. Nothing heavy (torch,
PEFT, transformers) is imported until a subcommand runs, so ``--help`` answers at once.
"""

from __future__ import annotations

import argparse
import functools
import importlib
import shlex
import sys
from collections.abc import Callable, Sequence
from typing import Any, Optional

from endodac_recipe.atomic_files import storage_failure_message

#: The subcommands, in the order a run goes through them, with the line ``endodac --help`` shows.
COMMANDS: dict[str, str] = {
    "prepare": "write data sets (synthetic endoscopy, raw SCARED, the synthetic foundation model)",
    "train": "self-supervised training, then evaluation and export of the adapter",
    "evaluate": "depth / pose / intrinsics metrics of a run or an export (JSON + Markdown)",
    "export": "PEFT adapter, heads and model card of a run; --merge, --onnx",
    "infer": "depth for an image, a folder of frames or a video",
}


def storage_failures_end_cleanly(main: Callable[..., int]) -> Callable[..., int]:
    """A subcommand's ``main`` that ends a write failed for lack of room (full disk, quota, file-size limit) with
    one line naming the file and the cause and exit status 1, instead of a traceback."""

    @functools.wraps(main)
    def wrapper(*args: Any, **kwargs: Any) -> int:
        try:
            return main(*args, **kwargs)
        except Exception as error:
            message = storage_failure_message(error)
            if message is None:
                raise
            print(f"error: {message}", file=sys.stderr)
            return 1

    return wrapper


def deprecated_alias(new: str) -> type[argparse.Action]:
    """An ``argparse`` action for an old flag kept for one release: it stores into the new flag's destination and
    says, on stderr, which flag replaces it."""

    class DeprecatedAlias(argparse._StoreAction):
        def __call__(self, parser: argparse.ArgumentParser, namespace: Any, values: Any, option: Any = None) -> None:
            print(
                f"warning: {option} is deprecated and will be removed in the next release; use {new} (same values).",
                file=sys.stderr,
            )
            super().__call__(parser, namespace, values, option)

    return DeprecatedAlias


def command_parser(prog: str, doc: str | None) -> argparse.ArgumentParser:
    """A subcommand's parser: its module docstring as the description, laid out as written."""
    return argparse.ArgumentParser(prog=prog, description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)


def command_line(prog: str, argv: Optional[Sequence[str]]) -> str:
    """The command as it was typed (``argv`` None: this process's), for the model card's "Reproduce"."""
    return prog + " " + " ".join(shlex.quote(a) for a in (argv if argv is not None else sys.argv[1:]))


def build_parser() -> argparse.ArgumentParser:
    """The top-level parser: it only picks the subcommand (which parses the rest itself)."""
    parser = argparse.ArgumentParser(
        prog="endodac",
        description="EndoDAC: self-supervised endoscopic depth with DV-LoRA + ConvNeck. "
        "Run `endodac COMMAND --help` for a command's options.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, summary in COMMANDS.items():
        sub.add_parser(name, help=summary, add_help=False)
    return parser


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Run ``endodac COMMAND ...``; returns the command's exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    # Only the first word goes to this parser: `-h` / a missing or unknown command answer here, the rest
    # (the subcommand's own `--help` included) belongs to the subcommand.
    command = build_parser().parse_args(argv[:1]).command
    module = importlib.import_module(f"endodac_recipe.cli.{command}")
    return module.main(argv[1:], prog=f"endodac {command}")
