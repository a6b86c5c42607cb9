"""``TrainConfig``'s options in four groups (data, model, optimisation, run): YAML flat, by group or dotted."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from endodac_recipe.cli.train import build_parser
from endodac_recipe.config import (
    OPTION_GROUPS,
    OPTIONS,
    DataOptions,
    ModelOptions,
    TrainConfig,
    config_from_arguments,
    quickstart_config,
)
from endodac_recipe.config.groups import GROUPS, flatten_options


def test_every_option_is_in_exactly_one_group() -> None:
    names = [name for group in OPTION_GROUPS.values() for name in group]
    # 58 with --motion, --ssim-weight, --reprojection, --auto-mask, --intrinsics-verdict, --multiscale-loss and
    # --depth-start
    assert sorted(names) == sorted(OPTIONS) and len(names) == 58
    assert len(names) == len(set(names)) and tuple(OPTION_GROUPS) == ("data", "model", "optimisation", "run")
    assert tuple(f.name for f in dataclasses.fields(TrainConfig)) == tuple(OPTION_GROUPS)
    for group, cls in GROUPS.items():  # each group's dataclass holds exactly its options
        assert [OPTIONS[name] for name in OPTION_GROUPS[group]] == [(group, f.name) for f in dataclasses.fields(cls)]
    assert OPTIONS["data"] == ("data", "kind") and OPTIONS["backbone"] == ("model", "backbone")


def test_grouped_view_holds_every_value_under_its_group() -> None:
    config = quickstart_config(output_dir="out", lr=3e-4)
    grouped = config.to_dict()
    assert isinstance(config.model, ModelOptions) and isinstance(config.data, DataOptions)
    assert grouped["model"]["backbone"] == "vits" and grouped["optimisation"]["lr"] == pytest.approx(3e-4)
    assert grouped["data"]["kind"] == "synthetic" and grouped["run"]["output_dir"] == "out"
    assert config.data.kind == "synthetic" and config.flat()["data"] == "synthetic"
    by_flat_name = {name: grouped[group][attribute] for name, (group, attribute) in OPTIONS.items()}
    assert by_flat_name == config.flat() and len(by_flat_name) == sum(len(g) for g in grouped.values())
    assert TrainConfig.from_dict(grouped) == config == TrainConfig.from_dict(config.flat())


def test_yaml_by_group_or_dotted_reads_as_the_flat_yaml(tmp_path: Path) -> None:
    flat, grouped, dotted = tmp_path / "flat.yaml", tmp_path / "grouped.yaml", tmp_path / "dotted.yaml"
    flat.write_text("data: video\ndata_path: clip.mp4\nbackbone: vits\nlr: 2.0e-4\noutput_dir: r\n")
    grouped.write_text(
        "data:\n  data: video\n  data_path: clip.mp4\nmodel:\n  backbone: vits\n"
        "optimisation:\n  lr: 2.0e-4\nrun:\n  output_dir: r\n"
    )
    dotted.write_text(
        "data: video\ndata.data_path: clip.mp4\nmodel.backbone: vits\noptimisation.lr: 2.0e-4\nrun.output_dir: r\n"
    )
    expected = TrainConfig.from_yaml(flat).to_dict()
    assert TrainConfig.from_yaml(grouped).to_dict() == expected == TrainConfig.from_yaml(dotted).to_dict()
    # flags still override a grouped file
    args = build_parser().parse_args(["--config", str(grouped), "--backbone", "vitb"])
    assert config_from_arguments(args).model.backbone == "vitb"


def test_an_option_under_the_wrong_group_or_given_twice_is_named() -> None:
    with pytest.raises(ValueError, match=r"option model\.lr: it is in optimisation"):
        flatten_options({"model": {"lr": 1e-3}})
    with pytest.raises(ValueError, match=r"option run\.colour: no group has it"):
        flatten_options({"run.colour": "red"})
    with pytest.raises(ValueError, match="option lr is given twice"):
        flatten_options({"lr": 1e-3, "optimisation": {"lr": 1e-4}})
    assert flatten_options({"data": "scared", "split": "train"}) == {"data": "scared", "split": "train"}


def test_help_shows_the_flags_by_group() -> None:
    text = build_parser().format_help()
    positions = [text.index(f"{group} options:") for group in OPTION_GROUPS]
    assert positions == sorted(positions)
    model = text[positions[1] : positions[2]]
    assert "--backbone" in model and "--lr " not in model
