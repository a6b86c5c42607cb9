"""The training configuration: four typed option groups in one dataclass, read from flags and YAML, saved
beside each run (the groups: :mod:`endodac_recipe.config.groups`)."""

from __future__ import annotations

import argparse
import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, get_args, get_origin, get_type_hints

import yaml

from endodac_recipe.atomic_files import write_text_atomic

# The front door: other packages import the data kinds' registry and the groups' names from here (``X as X``: a
# name exported, not used here).
from endodac_recipe.config.data_kinds import DATA_KINDS as DATA_KINDS
from endodac_recipe.config.data_kinds import DEPTH_EVAL_KINDS as DEPTH_EVAL_KINDS
from endodac_recipe.config.data_kinds import POSE_EVAL_KINDS as POSE_EVAL_KINDS
from endodac_recipe.config.data_kinds import SCARED_INTRINSICS as SCARED_INTRINSICS
from endodac_recipe.config.data_kinds import TRAIN_KINDS
from endodac_recipe.config.data_kinds import DataKind as DataKind
from endodac_recipe.config.data_kinds import data_kind as data_kind
from endodac_recipe.config.data_kinds import published_depth_caps as published_depth_caps
from endodac_recipe.config.groups import (
    GROUPS,
    OPTION_GROUPS,
    OPTIONS,
    PATCH,
    DataOptions,
    ModelOptions,
    OptimisationOptions,
    RunOptions,
    flag,
    flatten_options,
    option_field,
)
from endodac_recipe.config.groups import PYRAMID as PYRAMID
from endodac_recipe.config.values import OptionTypeError, read_options

#: The kinds ``--data`` may train on (the registry: :mod:`endodac_recipe.config.data_kinds`).
TRAIN_DATA: tuple[str, ...] = TRAIN_KINDS
#: What the training summary and every depth report say of a run without --weights.
RANDOM_WEIGHTS_NOTE = (
    "The DepthNet started from random weights (no --weights), not from a pretrained Depth Anything model, so "
    "its depth is only as good as these few training steps made it: compare it with the constant depth floor."
)


@dataclass
class TrainConfig:
    """Everything a training run needs, in four groups. Defaults are the paper's (SCARED at 256×320, ViT-B, 20
    epochs).

    ``python -m endodac_recipe.train`` with no arguments uses :func:`quickstart_config` instead: the
    built-in synthetic data, a small ViT-S DepthNet at a small resolution, a few minutes on a CPU. Code that
    has options by their flat names builds a config with :meth:`from_dict` or :func:`quickstart_config`.
    """

    data: DataOptions = field(default_factory=DataOptions)
    model: ModelOptions = field(default_factory=ModelOptions)
    optimisation: OptimisationOptions = field(default_factory=OptimisationOptions)
    run: RunOptions = field(default_factory=RunOptions)

    def __post_init__(self) -> None:
        for name, cls in GROUPS.items():
            if not isinstance(getattr(self, name), cls):
                raise TypeError(
                    f"TrainConfig.{name} must be {cls.__name__}; build a config from flat options with "
                    f"TrainConfig.from_dict."
                )
        model, data = self.model, self.data
        if model.motion == "ground-truth" and (data.kind != "synthetic" or model.intrinsics != "given"):
            raise ValueError(
                "--motion ground-truth warps with the data's exact poses: it needs --data synthetic and "
                f"--intrinsics given (got --data {data.kind}, --intrinsics {model.intrinsics})."
            )
        start, steps = self.optimisation.depth_start, self.optimisation.max_steps
        if model.motion == "ground-truth" and start > 0:
            raise ValueError(
                f"--depth-start {start} holds the DepthNet while the pose net learns, but --motion ground-truth "
                "has no pose net to warm up. Give --depth-start 0."
            )
        if steps and start >= steps:
            raise ValueError(
                f"--depth-start {start} holds the DepthNet for the whole run (--max-steps {steps}): it would never "
                "train. Give a --depth-start below --max-steps."
            )
        # The ViT's default size follows the frame size: the only default that spans two groups.
        if not model.vit_height:
            model.vit_height = max(PATCH, round(data.height * 7 / 8 / PATCH) * PATCH)
        if not model.vit_width:
            model.vit_width = max(PATCH, round(data.width * 7 / 8 / PATCH) * PATCH)

    # ---------------------------------------------------------------------------- files
    def to_dict(self) -> dict[str, dict[str, Any]]:
        """The options by group and attribute (``{"data": {"kind": ...}, "model": {...}, ...}``)."""
        return dataclasses.asdict(self)

    def flat(self) -> dict[str, Any]:
        """The options by flat name (``{"data": ..., "backbone": ..., "lr": ...}``), as flags and errors name them."""
        return {name: getattr(getattr(self, group), attribute) for name, (group, attribute) in OPTIONS.items()}

    def with_options(self, **flat: Any) -> "TrainConfig":
        """A copy with the options named by flat name changed, checked as a new config."""
        return TrainConfig.from_dict({**self.flat(), **flat})

    def save_yaml(self, path: Path | str) -> None:
        """Write the options flat, by their flag names in group order: a user edits the file or adds a key
        (``max_steps: 3``) the way flags name options, and ``--config`` reads it back."""
        write_text_atomic(path, yaml.safe_dump(self.flat(), sort_keys=False))

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> "TrainConfig":
        """From options flat (``backbone: vits``), by group (``model: {backbone: vits}``) or dotted.

        Dotted keys name the group: ``model.backbone: vits``. Flat is how ``config.yaml`` is written, and how
        the training checkpoints were written before the groups.
        """
        values = flatten_options(values)
        unknown = sorted(set(values) - set(OPTIONS))
        if unknown:
            raise ValueError(f"unknown training option(s) {unknown}; see python -m endodac_recipe.train --help.")
        groups: dict[str, dict[str, Any]] = {group: {} for group in GROUPS}
        for name, value in values.items():
            group, attribute = OPTIONS[name]
            groups[group][attribute] = value
        return cls(**{group: GROUPS[group](**options) for group, options in groups.items()})

    @classmethod
    def from_yaml(cls, path: Path | str) -> "TrainConfig":
        try:
            return cls.from_dict(read_options(path))
        except OptionTypeError as error:
            raise OptionTypeError(f"{path}: {error}") from None

    @property
    def run_dir(self) -> Path:
        return Path(self.run.output_dir)


#: The starts measured to train on the synthetic testbed where the paper's do not (``benchmarks/README.md``, "What
#: changed since the 60-step table" and "Why the lighting modules collapsed the depth"; the cpu table,
#: ``benchmarks/results/paper_tables.json``; each listed with its measurement in ``docs/fidelity.md``): the
#: decoders from Depth Anything's own head, temporal pose pairs, the pose output x 0.01, the appearance flow from zero
#: heads trained only on matching the registered source, and the warm decoders at :data:`DECODER_LR_SHARE` of
#: ``--lr``. The ``quickstart`` and ``adapted`` presets start from them; ``paper`` (the dataclass defaults) does not.
ADAPTED_STARTS: dict[str, Any] = dict(
    decoder_init="depth-anything",
    pose_input_order="temporal",
    pose_scale=1e-2,
    appearance_flow_init="zero",
    appearance_flow_loss="registration",
)
#: The paper's and the reference's values of the same options (and ``decoder_lr`` 0: one learning rate): the option
#: defaults, ``--preset paper``.
PAPER_STARTS: dict[str, Any] = {name: option_field(name).default for name in (*ADAPTED_STARTS, "decoder_lr")}
#: The warm decoders' learning rate as a share of ``--lr`` in the presets with :data:`ADAPTED_STARTS` (``--decoder-lr``
#: is that rate unless YAML or a flag gives it; chosen on the target's validation split, ``benchmarks/README.md``).
DECODER_LR_SHARE = 0.01

#: Where a run's options start before YAML and flags override them (``--preset``). The dataclass defaults are
#: the paper's (``paper``); ``adapted`` is the paper's sizes with :data:`ADAPTED_STARTS`, the default for any data
#: but the built-in synthetic set and with ``--config``; the quickstart is synthetic endoscopy, ViT-S, 96×128, about
#: 3 minutes on 2 CPU cores (benchmarks/README.md, "The default job"), with :data:`ADAPTED_STARTS` too.
PRESETS: dict[str, dict[str, Any]] = {
    "quickstart": dict(
        data="synthetic",
        backbone="vits",
        height=96,
        width=128,
        max_steps=60,
        warmup_steps=40,
        batch_size=4,
        num_workers=1,
        lr=2e-4,
        flow_lr=2e-4,
        checkpoint_every=1000,
        log_every=10,
        **ADAPTED_STARTS,
    ),
    "adapted": dict(ADAPTED_STARTS),
    "paper": {},
}
#: The presets whose warm decoders train at :data:`DECODER_LR_SHARE` of ``--lr``.
ADAPTED_PRESETS = ("quickstart", "adapted")
#: What each preset is, in the line ``train`` prints.
PRESET_SUMMARIES: dict[str, str] = {
    "quickstart": "built-in synthetic endoscopy, ViT-S DepthNet at 96×128, 60 steps (about 3 minutes on a 2-core CPU), "
    "the measured starts (temporal pose pairs, pose x 0.01, appearance flow from zero; with --weights the decoders "
    "warm-started at lr / 100)",
    "adapted": "the paper's sizes (ViT-B at 256×320, batch 8, 20 epochs, lr 1e-4, DV-LoRA warm-up 5000 steps) with the "
    "measured starts (temporal pose pairs, pose x 0.01, appearance flow from zero; with --weights the decoders "
    "warm-started at lr / 100)",
    "paper": "the paper's settings exactly: ViT-B at 256×320, batch 8, 20 epochs, lr 1e-4, DV-LoRA warm-up 5000 steps, "
    "random decoders, [source, target] pose pairs, pose x 0.001, appearance flow from random heads",
}


#: What each value of :func:`starts_of` means, in the summary ``train`` prints.
STARTS_SUMMARIES: dict[str, str] = {
    "adapted": "adapted (the measured starts: temporal pose pairs, pose x 0.01, appearance flow from zero, the "
    "decoders warm at their own rate from a trained head or random from a random DepthNet; docs/fidelity.md)",
    "paper": "the paper's (random decoders, one learning rate, [source, target] pose pairs, pose x 0.001, "
    "appearance flow from random heads)",
    "mixed": "mixed (some of the measured starts, some of the paper's: see config.yaml)",
}


def starts_of(config: "TrainConfig") -> str:
    """Which starts a run's options are: ``"adapted"`` (:data:`ADAPTED_STARTS` as :func:`preset_options` sets them:
    with weights the decoders warm at their own rate, without them random at ``lr``), ``"paper"`` (the paper's, one
    learning rate), else ``"mixed"`` (some of each; the training summary says it)."""
    flat = config.flat()
    measured = all(flat[name] == value for name, value in ADAPTED_STARTS.items() if name != "decoder_init")
    decoders = (flat["decoder_init"], flat["decoder_lr"] > 0)
    if measured and decoders == (("depth-anything", True) if flat["weights"] else ("random", False)):
        return "adapted"
    if all(flat[name] == value for name, value in PAPER_STARTS.items()):
        return "paper"
    return "mixed"


def preset_options(preset: str, given: dict[str, Any]) -> dict[str, Any]:
    """The options ``preset`` sets for a run whose own options (YAML, flags) are ``given``, flat.

    In the presets with :data:`ADAPTED_STARTS` the decoders' start depends on the DepthNet: with ``--weights`` (a
    trained head to copy) they are warm-started and train at :data:`DECODER_LR_SHARE` of ``lr``; a random DepthNet
    (no weights, as the quickstart) has no head worth copying, so its decoders start random at ``lr``, as the paper's
    (the quickstart measured both: ``benchmarks/README.md``, "The default job"). What ``given`` sets is not changed.
    """
    values = dict(PRESETS[preset])
    if preset not in ADAPTED_PRESETS:
        return values
    if not given.get("weights", values.get("weights")):
        values["decoder_init"] = "random"
        return values
    if given.get("decoder_init", values["decoder_init"]) != "depth-anything":
        return values  # random decoders asked for: one learning rate, as the paper's
    lr = given.get("lr", values.get("lr", option_field("lr").default))
    try:  # YAML reads 4e-4 (no dot) as text; TrainConfig.from_dict converts it, and names a wrong type
        rate = float(lr) if not isinstance(lr, bool) else None
    except (TypeError, ValueError):
        rate = None
    if rate is not None:
        values["decoder_lr"] = float(f"{rate * DECODER_LR_SHARE:.6g}")
    return values


def quickstart_config(**overrides: Any) -> TrainConfig:
    """The built-in default job (``--preset quickstart``): synthetic endoscopy, ViT-S, 96×128, 60 steps, the
    measured starts (:data:`ADAPTED_STARTS`; :func:`preset_options`: random decoders without ``weights``)."""
    return TrainConfig.from_dict({**preset_options("quickstart", overrides), **overrides})


# ------------------------------------------------------------------------------- command line
def _option_type(name: str) -> Any:
    group, attribute = OPTIONS[name]
    return get_type_hints(GROUPS[group])[attribute]


def add_config_arguments(parser: argparse.ArgumentParser) -> None:
    """One flag per option (:data:`OPTIONS`), by group; defaults stay unset so YAML and presets can fill them."""
    for title, names in OPTION_GROUPS.items():
        group = parser.add_argument_group(f"{title} options")
        for name in names:
            _add_option(group, name, option_field(name), _option_type(name))
    # `--resume` as a plain switch too (`--resume` alone means on).
    for action in parser._actions:
        if action.dest == "resume":
            action.nargs = "?"
            action.const = "on"


def _add_option(parser: argparse._ActionsContainer, name: str, f: dataclasses.Field, kind: Any) -> None:
    """The flag of option ``name``: on / off for booleans, choices for literals, typed values otherwise."""
    help_text = f.metadata.get("help", "")
    origin = get_origin(kind)
    if kind is bool:
        # The values once: a help text that already says "(on/off)" keeps its own.
        on_off = help_text if "(on/off)" in help_text else help_text + " (on/off)"
        parser.add_argument(flag(name), choices=["on", "off"], default=None, help=on_off)
    elif origin is Literal:
        parser.add_argument(flag(name), choices=list(get_args(kind)), default=None, help=help_text)
    elif name == "frame_ids":
        parser.add_argument(flag(name), type=int, nargs="+", default=None, help=help_text)
    elif name == "camera_intrinsics":
        parser.add_argument(
            flag(name), type=float, nargs=4, default=None, metavar=("FX", "FY", "CX", "CY"), help=help_text
        )
    elif kind is int:
        parser.add_argument(flag(name), type=int, default=None, help=help_text)
    elif kind is float:
        parser.add_argument(flag(name), type=float, default=None, help=help_text)
    else:
        parser.add_argument(flag(name), type=str, default=None, help=help_text)


def config_from_arguments(args: argparse.Namespace) -> TrainConfig:
    """The run's configuration from the parsed flags (see :func:`resolve_arguments`)."""
    return resolve_arguments(args)[0]


def resolve_arguments(args: argparse.Namespace) -> tuple[TrainConfig, str]:
    """Resolve the options: a preset, then ``--config`` YAML, then flags; returns the config and where it started.

    The preset is ``--preset``, else ``adapted`` with ``--config``, else ``quickstart`` for synthetic data (the
    no-argument run) and ``adapted`` for any other data; ``--preset paper`` is the paper's settings exactly. In the
    presets with :data:`ADAPTED_STARTS`, the decoders' start follows the DepthNet (:func:`preset_options`).
    ``--resume`` of a run folder without ``--config`` starts from the run's own ``config.yaml`` (flat as written
    before the groups, or by group) instead (returned as ``"resume"``).
    """
    given: dict[str, Any] = {}
    for name in OPTIONS:
        value = getattr(args, name, None)
        if value is None:
            continue
        # Only boolean options take on / off: `--output-dir off` is a folder named off.
        given[name] = (value == "on") if _option_type(name) is bool else value
    config_file, preset = getattr(args, "config", None), getattr(args, "preset", None)
    if not config_file and given.get("resume") and given.get("output_dir"):
        saved = Path(given["output_dir"]) / "config.yaml"
        if saved.is_file():
            if preset:
                raise ValueError(f"--preset {preset} with --resume: a resumed run keeps its own options ({saved}).")
            return TrainConfig.from_dict({**flatten_options(read_options(saved)), **given}), "resume"
    if preset is None:
        preset = "adapted" if config_file or given.get("data", "synthetic") != "synthetic" else "quickstart"
    own: dict[str, Any] = {}
    if config_file:
        try:
            own.update(flatten_options(read_options(config_file)))
        except OptionTypeError as error:
            raise OptionTypeError(f"{config_file}: {error}") from None
    own.update(given)
    try:
        return TrainConfig.from_dict({**preset_options(preset, own), **own}), preset
    except OptionTypeError as error:
        if not config_file:
            raise
        raise OptionTypeError(f"{config_file}: {error}") from None
