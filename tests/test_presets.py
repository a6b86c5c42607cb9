"""``train --preset quickstart|paper``: where the options start, which the command says, under YAML and flags."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from endodac_recipe.cli.train import build_parser, main
from endodac_recipe.config import OPTIONS, PRESETS, TrainConfig, quickstart_config, resolve_arguments
from endodac_recipe.config.groups import option_field


def _resolve(*argv: str) -> tuple[TrainConfig, str]:
    return resolve_arguments(build_parser().parse_args(list(argv)))


def _options(config: TrainConfig) -> dict:
    return {k: v for k, v in config.flat().items() if k != "output_dir"}


def test_no_argument_is_the_quickstart_and_other_data_the_paper() -> None:
    config, preset = _resolve()
    assert preset == "quickstart" and _options(config) == _options(quickstart_config())
    assert (config.model.backbone, config.data.height, config.data.width, config.optimisation.max_steps) == (
        "vits",
        96,
        128,
        60,
    )
    config, preset = _resolve("--data", "scared", "--data-path", "x")
    paper = TrainConfig.from_dict({"data": "scared", "data_path": "x"})
    assert preset == "paper" and _options(config) == _options(paper)
    assert (
        config.model.backbone,
        config.data.height,
        config.optimisation.epochs,
        config.optimisation.warmup_steps,
    ) == ("vitb", 256, 20, 5000)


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
    config, preset = _resolve("--config", str(yaml))  # a YAML file starts from the paper's settings, as before
    assert preset == "paper" and (config.model.backbone, config.data.width, config.optimisation.max_steps) == (
        "vitb",
        96,
        5,
    )
    config, preset = _resolve("--preset", "quickstart", "--config", str(yaml), "--max-steps", "7")
    assert preset == "quickstart" and (config.model.backbone, config.data.width, config.optimisation.max_steps) == (
        "vits",
        96,
        7,
    )
    assert set(PRESETS["quickstart"]) <= set(OPTIONS)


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
        (["--data", "folder"], "preset paper: the paper's settings: ViT-B at 256×320"),
    ],
)
def test_train_says_which_preset_it_uses(
    argv: list[str], line: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # Stopped by the missing data before any training: the preset line comes first.
    assert main([*argv, "--data-path", str(tmp_path / "missing"), "--output-dir", str(tmp_path / "run")]) == 2
    out = capsys.readouterr()
    assert out.out.splitlines()[0].startswith(line) and "does not exist" in out.err
