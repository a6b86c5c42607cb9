"""Writing an export folder from a trained run (the layout: :mod:`endodac_recipe.artifacts.layout`)."""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path
from typing import Any, Optional

import peft
from torch import nn

import dvlora
from endodac_recipe.artifacts.intrinsics import run_intrinsics
from endodac_recipe.artifacts.layout import (
    EXPORT_FORMAT,
    EXPORT_JSON,
    depth_net_description,
    read_export_json,
    weights_digest,
)
from endodac_recipe.artifacts.loaded_model import ExportError
from endodac_recipe.artifacts.model_card import model_card
from endodac_recipe.artifacts.onnx import export_adapter_onnx, require_extra
from endodac_recipe.atomic_files import save_safetensors, write_text_atomic
from endodac_recipe.config import ModelOptions
from endodac_recipe.models import DepthNet, load_depth_anything
from endodac_recipe.training.run_folder import RunFolder, TrainedRun


def export_run(
    run: Path | str | TrainedRun,
    output_dir: Path | str,
    *,
    adapter_name: str = "default",
    merge: bool = False,
    include_base: bool = False,
    evaluation: Optional[str] = None,
    command: Optional[str] = None,
    onnx: bool = False,
    as_lora: bool = False,
) -> Path:
    """Export a training run (layout: :mod:`endodac_recipe.artifacts.layout`). Returns the export folder.

    Args:
        run: a run folder (its last checkpoint is loaded), or a
            :class:`~endodac_recipe.training.run_folder.TrainedRun` whose networks are in memory (right after training).
        evaluation: the run's evaluation (Markdown) for the model card.
        onnx: (implies ``merge``) also write ``onnx/<name>/depth_net.onnx`` (see :mod:`endodac_recipe.artifacts.onnx`).
        as_lora: also write ``adapters/<name>/lora/``: the DepthNet adapter as a plain PEFT LoRA adapter with its
            decoders (``dvlora.save_as_lora``, exact), which loads where dvlora is not installed. Needs a run
            without ConvNeck (``--conv-neck off``).

    Raises:
        ExportError: the folder already holds an export of another DepthNet (architecture or base
            weights), or already has an adapter of that name.
        MissingExtraError: ``onnx=True`` without onnx / onnxruntime installed.
        ExportError: ``as_lora=True`` for a run with ConvNeck blocks or a fully fine-tuned DepthNet.
    """
    if onnx:
        require_extra()  # before any file is written
        merge = True
    trained = run if isinstance(run, TrainedRun) else RunFolder(Path(run)).load()[0]
    system, config = trained.system, trained.config
    if as_lora:
        _check_lora_export(system.depth, config.model)  # before any file is written
    out = Path(output_dir)
    out.mkdir(parents=True, exist_ok=True)
    info = _folder_info(trained, out, adapter_name, include_base)
    info["adapters"][adapter_name] = _write_adapter(trained, out, adapter_name)
    if as_lora:
        dvlora.save_as_lora(out / "adapters" / adapter_name / "lora", system.depth)
        info["adapters"][adapter_name]["lora"] = f"adapters/{adapter_name}/lora"
    if merge:
        merged = _merged_depth_net(system.depth)
        path = out / "merged" / f"{adapter_name}.safetensors"
        save_safetensors(path, merged.state_dict(), metadata={"format": "endodac-merged-depthnet"})
        info["merged"][adapter_name] = {
            "path": f"merged/{adapter_name}.safetensors",
            "conv_neck": _neck_description(system.depth, config.model),
        }
    if onnx:
        info["onnx"][adapter_name] = export_adapter_onnx(merged, out, adapter_name, config, trained.run.root)
    write_text_atomic(out / EXPORT_JSON, json.dumps(info, indent=2))
    write_text_atomic(out / "README.md", model_card(info, config, evaluation, command))
    return out


def _check_lora_export(depth: nn.Module, model: ModelOptions) -> None:
    if model.adapter == "full":
        raise ExportError("--as-lora exports an adapter as LoRA, but this run fine-tuned the whole DepthNet.")
    try:
        dvlora.check_lora_convertible(depth)
    except TypeError as error:
        raise ExportError(f"--as-lora: {error} For a recipe run: train with --conv-neck off.") from error


def _folder_info(trained: TrainedRun, out: Path, adapter_name: str, include_base: bool) -> dict[str, Any]:
    """``endodac_export.json`` before this adapter: the folder's own, checked to share this run's frozen DepthNet."""
    config = trained.config
    description = depth_net_description(_base_of(trained.system.depth))
    digest = _base_identity(trained.run, config.model)
    existing = read_export_json(out) if (out / EXPORT_JSON).is_file() else None
    if existing is not None:
        if existing["depth_net"] != description or existing["base"].get("sha256") != digest:
            raise ExportError(
                f"{out} holds an export of another DepthNet (architecture or base weights differ); adapters can "
                "only share a folder when they adapt the same frozen model. Choose another --output."
            )
        if adapter_name in existing["adapters"]:
            raise ExportError(f"{out} already has an adapter named {adapter_name!r}; pass another --adapter-name.")
    info: dict[str, Any] = {
        "format": EXPORT_FORMAT,
        "depth_net": description,
        "base": _export_base(trained.run, config.model, out, include_base, digest),
        "input_size": [config.data.height, config.data.width],
        "min_depth": config.model.min_depth,
        "max_depth": config.model.max_depth,
        "adapters": {},
        "merged": {},
        "onnx": {},
    }
    if existing is not None:
        info["adapters"], info["merged"] = existing["adapters"], existing["merged"]
        info["onnx"] = existing.get("onnx", {})
    return info


def _write_adapter(trained: TrainedRun, out: Path, adapter_name: str) -> dict[str, Any]:
    """Write the adapter (PEFT format, or the whole fine-tuned DepthNet) and the Pose-Intrinsics net; its entry."""
    system, config = trained.system, trained.config
    folder = out / "adapters" / adapter_name
    folder.mkdir(parents=True, exist_ok=True)
    if config.model.adapter == "full":
        save_safetensors(folder / "depth_net.safetensors", system.depth.state_dict())
    else:
        system.depth.save_pretrained(str(folder), selected_adapters=["default"])
        if adapter_name != "default":
            _flatten_named(folder, "default")
    save_safetensors(folder / "pose_intrinsics.safetensors", system.pose.state_dict())
    return {
        "kind": config.model.adapter,
        "path": f"adapters/{adapter_name}",
        "pose": f"adapters/{adapter_name}/pose_intrinsics.safetensors",
        "pose_net": {
            "input_order": system.pose.input_order,
            "pose_scale": system.pose.pose_scale,
            "principal_point": system.pose.principal_point,
        },
        "intrinsics": run_intrinsics(system.pose, config),
        "input_size": [config.data.height, config.data.width],
        "min_depth": config.model.min_depth,
        "max_depth": config.model.max_depth,
        "run": str(trained.run.root),
        "step": trained.step,
        "data": config.data.kind,
        "lighting": config.model.lighting,
        "intrinsics_mode": config.model.intrinsics,
    }


def _flatten_named(folder: Path, name: str) -> None:
    # PEFT writes non-default adapters into <dir>/<name>/; an export keeps one adapter per folder.
    nested = folder / name
    if nested.is_dir():
        for item in nested.iterdir():
            shutil.move(str(item), folder / item.name)
        nested.rmdir()


def _base_of(depth: nn.Module) -> DepthNet:
    net = depth.get_base_model() if isinstance(depth, peft.PeftModel) else depth
    if not isinstance(net, DepthNet):
        raise ExportError(f"expected a DepthNet, got {type(net).__name__}")
    return net


def _base_identity(run: RunFolder, model: ModelOptions) -> str:
    """What identifies the frozen DepthNet of a run: the digest of its saved random base or of its weights."""
    return weights_digest(run.base_weights if run.base_weights.is_file() else Path(model.weights))


def _export_base(run: RunFolder, model: ModelOptions, out: Path, include_base: bool, digest: str) -> dict[str, Any]:
    """Write (or refer to) the frozen DepthNet; an existing export's base was checked to be the same one."""
    target = out / "base" / "depth_net.safetensors"
    if run.base_weights.is_file():
        if not target.exists():
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(run.base_weights, target)
        return {"file": "base/depth_net.safetensors", "sha256": digest, "weights": None}
    weights = Path(model.weights)
    if include_base:
        if not target.exists():
            net = load_depth_anything(weights, version=model.version, vit_size=(model.vit_height, model.vit_width))
            save_safetensors(target, net.state_dict())
        return {
            "file": "base/depth_net.safetensors",
            "sha256": digest,
            "weights": str(weights),
            "version": model.version,
        }
    return {"file": None, "sha256": digest, "weights": str(weights.resolve()), "version": model.version}


def _neck_description(depth: nn.Module, model: ModelOptions) -> Optional[dict[str, Any]]:
    if model.adapter == "full" or not isinstance(depth, peft.PeftModel):
        return None
    cfg = depth.resolved_config("default")  # conv_neck_layers=None in the config means "this model's default"
    return {
        "conv_neck_layers": list(cfg.conv_neck_layers or []),
        "conv_neck_ratio": cfg.conv_neck_ratio,
        "conv_neck_kernel_size": cfg.conv_neck_kernel_size,
    }


def _merged_depth_net(depth: nn.Module) -> DepthNet:
    import copy

    if isinstance(depth, peft.PeftModel):
        return copy.deepcopy(depth).merge_and_unload()
    return depth


def print_sizes(folder: Path | str, stream=None) -> None:
    """Print the size of every file of an export (to ``stream``, default: the current ``sys.stdout``)."""
    stream = stream if stream is not None else sys.stdout
    folder = Path(folder)
    for path in sorted(p for p in folder.rglob("*") if p.is_file()):
        print(f"  {path.relative_to(folder)}  {path.stat().st_size / 1e6:9.2f} MB", file=stream)
