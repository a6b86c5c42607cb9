"""``train --preset quickstart|adapted|paper``: where the options start, which the command says, under YAML and
flags; the measured starts (``ADAPTED_STARTS``) in the quickstart and on any data, the paper's with ``--preset
paper``."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from endodac_recipe.cli.train import build_parser, main
from endodac_recipe.config import (
    ADAPTED_STARTS,
    DECODER_LR_SHARE,
    OPTIONS,
    PRESETS,
    TRAIN_KINDS,
    TrainConfig,
    quickstart_config,
    resolve_arguments,
    starts_of,
)
from endodac_recipe.config.groups import option_field


def _resolve(*argv: str) -> tuple[TrainConfig, str]:
    return resolve_arguments(build_parser().parse_args(list(argv)))


def _options(config: TrainConfig) -> dict:
    return {k: v for k, v in config.flat().items() if k != "output_dir"}


def _starts(config: TrainConfig) -> dict:
    return {name: config.flat()[name] for name in (*ADAPTED_STARTS, "decoder_lr")}


#: The paper's starts as the option dataclasses default them (written out: the test must not read them from the code
#: it checks).
PAPER_STARTS = dict(
    decoder_init="random",
    pose_input_order="source_target",
    pose_scale=1e-3,
    appearance_flow_init="default",
    appearance_flow_loss="full",
    decoder_lr=0.0,
)
MEASURED_STARTS = dict(
    decoder_init="depth-anything",
    pose_input_order="temporal",
    pose_scale=1e-2,
    appearance_flow_init="zero",
    appearance_flow_loss="registration",
)


def test_no_argument_is_the_quickstart_and_other_data_the_adapted_preset() -> None:
    config, preset = _resolve()
    assert preset == "quickstart" and _options(config) == _options(quickstart_config())
    assert (config.model.backbone, config.data.height, config.data.width, config.optimisation.max_steps) == (
        "vits",
        96,
        128,
        60,
    )
    # the measured starts; a random DepthNet (no --weights) has no trained head to warm the decoders from
    random_decoders = {**MEASURED_STARTS, "decoder_init": "random", "decoder_lr": 0.0}
    assert _starts(config) == random_decoders and starts_of(config) == "adapted"
    config, _ = _resolve("--weights", "depth_anything_vits14.pth")  # with weights: warm, at 1/100 of lr 2e-4
    assert _starts(config) == {**MEASURED_STARTS, "decoder_lr": pytest.approx(2e-6)} and starts_of(config) == "adapted"
    for data in (kind for kind in TRAIN_KINDS if kind != "synthetic"):
        config, preset = _resolve("--data", data, "--data-path", "x", "--weights", "w.pth")
        paper_sizes = TrainConfig.from_dict(
            {"data": data, "data_path": "x", "weights": "w.pth", **MEASURED_STARTS, "decoder_lr": 1e-6}
        )
        assert preset == "adapted" and _options(config) == _options(paper_sizes), data
        assert starts_of(config) == "adapted"
        config, _ = _resolve("--data", data, "--data-path", "x")
        assert _starts(config) == random_decoders and starts_of(config) == "adapted"
    assert (
        config.model.backbone,
        config.data.height,
        config.optimisation.epochs,
        config.optimisation.warmup_steps,
    ) == ("vitb", 256, 20, 5000)


def test_preset_paper_is_the_paper_exactly() -> None:
    for given in ({}, {"data": "folder", "data_path": "x"}):
        argv = [item for name, value in given.items() for item in (f"--{name.replace('_', '-')}", value)]
        config, preset = _resolve("--preset", "paper", *argv)
        assert preset == "paper" and _starts(config) == PAPER_STARTS and starts_of(config) == "paper"
        assert _options(config) == _options(TrainConfig.from_dict(given))


def test_the_decoders_rate_follows_lr_unless_given(tmp_path: Path) -> None:
    weights = ("--weights", "w.pth")
    config, _ = _resolve("--data", "folder", "--data-path", "x", "--lr", "3e-4", *weights)
    assert config.optimisation.decoder_lr == pytest.approx(3e-4 * DECODER_LR_SHARE) == pytest.approx(3e-6)
    config, _ = _resolve("--lr", "3e-4", "--decoder-lr", "5e-5", *weights)
    assert config.optimisation.decoder_lr == 5e-5
    yaml = tmp_path / "run.yaml"
    for written in ("4.0e-4", "4e-4"):  # YAML 1.2 reads 4e-4 (no dot) as text; the option converts it
        yaml.write_text(f"lr: {written}\nweights: w.pth\n")
        assert _resolve("--config", str(yaml))[0].optimisation.decoder_lr == pytest.approx(4e-6), written
    config, _ = _resolve("--decoder-init", "random", *weights)  # random decoders asked for: one rate, the paper's
    assert config.optimisation.decoder_lr == 0.0
    yaml.write_text("decoder_lr: 0.0\nweights: w.pth\n")  # one learning rate, as the paper: the rest measured
    config, _ = _resolve("--config", str(yaml))
    assert config.optimisation.decoder_lr == 0.0 and starts_of(config) == "mixed"
    assert starts_of(quickstart_config(pose_scale=1e-3)) == "mixed"
    # what a run gives itself stays: warm decoders on a random DepthNet when asked for
    config = quickstart_config(decoder_init="depth-anything")
    assert config.model.decoder_init == "depth-anything" and starts_of(config) == "mixed"


def test_an_explicit_preset_and_what_overrides_it(tmp_path: Path) -> None:
    config, preset = _resolve("--preset", "paper")
    defaults = {
        name: option_field(name).default for name in OPTIONS if option_field(name).default is not dataclasses.MISSING
    }
    assert (
        preset == "paper" and config.data.kind == "scared" and config.model.backbone == defaults["backbone"] == "vitb"
    )
    config, preset = _resolve("--preset", "quickstart", "--data", "video", "--data-path", "clip.mp4", "--height", "64")
    assert (
        preset == "quickstart"
        and config.data.kind == "video"
        and config.data.height == 64
        and config.optimisation.max_steps == 60
    )
    yaml = tmp_path / "run.yaml"
    yaml.write_text("width: 96\nmax_steps: 5\n")
    config, preset = _resolve("--config", str(yaml))  # a YAML file starts from the paper's sizes, measured starts
    assert preset == "adapted" and (config.model.backbone, config.data.width, config.optimisation.max_steps) == (
        "vitb",
        96,
        5,
    )
    assert starts_of(config) == "adapted"
    config, preset = _resolve("--preset", "quickstart", "--config", str(yaml), "--max-steps", "7")
    assert preset == "quickstart" and (config.model.backbone, config.data.width, config.optimisation.max_steps) == (
        "vits",
        96,
        7,
    )
    assert all(set(values) <= set(OPTIONS) for values in PRESETS.values())


def test_a_resumed_run_keeps_its_own_options(tmp_path: Path) -> None:
    run = tmp_path / "run"
    run.mkdir()
    quickstart_config(output_dir=str(run), width=96).save_yaml(run / "config.yaml")
    config, preset = _resolve("--output-dir", str(run), "--resume")
    assert preset == "resume" and config.data.width == 96 and config.run.resume is True
    with pytest.raises(ValueError, match="--preset paper with --resume: a resumed run keeps its own options"):
        _resolve("--output-dir", str(run), "--resume", "--preset", "paper")


@pytest.mark.parametrize(
    "argv, line",
    [
        (["--preset", "quickstart", "--data", "folder"], "preset quickstart: built-in synthetic endoscopy, ViT-S"),
        (["--data", "folder"], "preset adapted: the paper's sizes (ViT-B at 256×320"),
        (["--preset", "paper", "--data", "folder"], "preset paper: the paper's settings exactly: ViT-B at 256×320"),
    ],
)
def test_train_says_which_preset_it_uses(
    argv: list[str], line: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # Stopped by the missing data before any training: the preset line comes first.
    assert main([*argv, "--data-path", str(tmp_path / "missing"), "--output-dir", str(tmp_path / "run")]) == 2
    out = capsys.readouterr()
    assert out.out.splitlines()[0].startswith(line) and "does not exist" in out.err
