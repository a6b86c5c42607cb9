"""Exports of trained runs, and loading a model from an export or a run.

An export folder::

    endodac_export.json                  how to rebuild: DepthNet architecture, base weights, adapters
    README.md                            model card (config, data, metrics, reproducing command)
    base/depth_net.safetensors           the frozen DepthNet (when the run started from random weights
                                         or --include-base; else the JSON names the Depth Anything file)
    adapters/<name>/adapter_config.json  PEFT format (DV-LoRA tensors + the four decoders)
    adapters/<name>/adapter_model.safetensors
    adapters/<name>/pose_intrinsics.safetensors   the Pose-Intrinsics net
    merged/<name>.safetensors            with --merge: one DepthNet state dict, adapters merged
    onnx/<name>/depth_net.onnx           with --onnx: that DepthNet as ONNX (see endodac_recipe.deploy)

Several adapters (one per endoscope) share one frozen DepthNet: export each run into the same folder
under its own ``--adapter-name``; ``load_model(folder, adapter=NAME)`` picks one (PEFT named adapters).
"""

from __future__ import annotations

import hashlib
import json
import shutil
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Optional

import peft
import torch
from safetensors import SafetensorError
from safetensors.torch import load_file
from torch import nn

import dvlora
from endodac_recipe.atomic_files import save_safetensors
from endodac_recipe.config import TrainConfig
from endodac_recipe.intrinsics import run_intrinsics
from endodac_recipe.models import DepthNet, DepthNetConfig, load_depth_anything
from endodac_recipe.models.pose_intrinsics import PoseIntrinsicsNet

EXPORT_FORMAT = "endodac-export/1"
EXPORT_JSON = "endodac_export.json"


class ExportError(ValueError):
    """An export folder is incomplete or does not fit the model it is loaded into."""


@dataclass
class LoadedModel:
    """A DepthNet (+ Pose-Intrinsics net) ready for inference.

    Attributes:
        depth: a ``peft.PeftModel`` (adapters), or a plain :class:`DepthNet` (merged / full); called as
            ``depth(images, mode="multiscale")``.
        pose: the Pose-Intrinsics net, or None (a merged-only export).
        input_size: (H, W) the run trained at; frames are resized to it.
        min_depth, max_depth: the disparity parameterisation (model units).
        intrinsics: learned normalised (fx, fy, cx, cy), or None.
        adapter: the active adapter name; adapters: all names available.
        source: where it was loaded from.
    """

    depth: nn.Module
    pose: Optional[PoseIntrinsicsNet]
    input_size: tuple[int, int]
    min_depth: float
    max_depth: float
    intrinsics: Optional[tuple[float, float, float, float]]
    adapter: str
    adapters: list[str]
    source: Path
    _switch: Optional[Callable[[str], "LoadedModel"]] = field(default=None, repr=False)

    def set_adapter(self, name: str) -> None:
        """Make ``name`` active: its DV-LoRA adapter, its Pose-Intrinsics net, intrinsics and input size."""
        if name not in self.adapters:
            raise ExportError(f"no adapter {name!r} in {self.source}; available: {', '.join(self.adapters)}.")
        if name == self.adapter:
            return
        if not isinstance(self.depth, peft.PeftModel) or self._switch is None:
            raise ExportError(f"{self.source} holds a merged model for {self.adapter!r} only.")
        self.depth.set_adapter(name)
        other = self._switch(name)
        self.pose, self.intrinsics, self.input_size = other.pose, other.intrinsics, other.input_size
        self.min_depth, self.max_depth = other.min_depth, other.max_depth
        self.adapter = name


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for chunk in iter(lambda: handle.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def depth_net_description(net: DepthNet) -> dict[str, Any]:
    """The :class:`DepthNetConfig` of ``net`` as JSON (the encoder as explicit shapes)."""
    cfg = net.config
    spec = cfg.spec
    return {
        "encoder": {k: (list(v) if isinstance(v, tuple) else v) for k, v in vars(spec).items()},
        "encoder_name": cfg.encoder if isinstance(cfg.encoder, str) else None,
        "version": cfg.version,
        "layer_indices": list(cfg.taps),
        "vit_size": list(cfg.vit_size) if cfg.vit_size else None,
        "imagenet_normalize": cfg.imagenet_normalize,
    }


def depth_net_from_description(desc: dict[str, Any]) -> DepthNet:
    from endodac_recipe.models import EncoderSpec

    encoder = desc.get("encoder_name") or EncoderSpec(
        **{k: (tuple(v) if isinstance(v, list) else v) for k, v in desc["encoder"].items()}
    )
    return DepthNet(
        DepthNetConfig(
            encoder=encoder,
            version=desc["version"],
            layer_indices=tuple(desc["layer_indices"]),
            vit_size=tuple(desc["vit_size"]) if desc.get("vit_size") else None,
            imagenet_normalize=desc["imagenet_normalize"],
        )
    )


def _read_json(folder: Path) -> dict[str, Any]:
    path = folder / EXPORT_JSON
    if not path.is_file():
        raise ExportError(f"{folder} is not an EndoDAC export: {EXPORT_JSON} is missing.")
    info = json.loads(path.read_text())
    if info.get("format") != EXPORT_FORMAT:
        raise ExportError(f"{path} has format {info.get('format')!r}, expected {EXPORT_FORMAT!r}.")
    return info


def _strict_load(module: nn.Module, state: dict[str, torch.Tensor], where: Path, what: str) -> None:
    """``load_state_dict(strict=True)`` with an :class:`ExportError` listing missing, unexpected and mis-shaped keys."""
    own = module.state_dict()
    missing, unexpected = sorted(set(own) - set(state)), sorted(set(state) - set(own))
    shapes = [
        f"{k} {tuple(state[k].shape)} in the file, {tuple(own[k].shape)} in the model"
        for k in sorted(set(own) & set(state))
        if own[k].shape != state[k].shape
    ]
    if missing or unexpected or shapes:
        raise ExportError(
            f"{where} does not fit the {what} in {EXPORT_JSON}: {len(missing)} missing keys (e.g. {missing[:3]}), "
            f"{len(unexpected)} unexpected (e.g. {unexpected[:3]}), {len(shapes)} with other shapes "
            f"(e.g. {shapes[:2]}). "
            "Was it exported from another architecture?"
        )
    module.load_state_dict(state, strict=True)


def _read_tensors(path: Path) -> dict[str, torch.Tensor]:
    """``safetensors.torch.load_file`` with an :class:`ExportError` naming a damaged (e.g. truncated) file."""
    try:
        return load_file(path)
    except (SafetensorError, OSError) as error:
        raise ExportError(
            f"{path} is not a readable safetensors file ({error}); the export is damaged: export the run again."
        ) from None


def _require(path: Path, what: str) -> Path:
    if not path.exists():
        raise ExportError(f"the export is missing {what}: {path} does not exist.")
    return path


# ------------------------------------------------------------------------------------------- export
def export_run(
    run_dir: Path | str,
    output_dir: Path | str,
    *,
    adapter_name: str = "default",
    merge: bool = False,
    include_base: bool = False,
    metrics: Optional[dict[str, Any]] = None,
    command: Optional[str] = None,
    onnx: bool = False,
) -> Path:
    """Export a training run (see the module docstring). Returns the export folder.

    ``onnx=True`` (implies ``merge``) also writes ``onnx/<name>/depth_net.onnx`` (see :mod:`endodac_recipe.deploy`).

    Raises:
        ExportError: the folder already holds an export of another DepthNet (architecture or base
            weights), or already has an adapter of that name.
        MissingExtraError: ``onnx=True`` without onnx / onnxruntime installed.
    """
    from endodac_recipe.training import RunFiles, load_trained_system

    if onnx:
        from endodac_recipe.deploy import require_extra

        require_extra()  # before any file is written
        merge = True
    run = RunFiles(Path(run_dir))
    system, config, state = load_trained_system(run.root)
    out = Path(output_dir)
    out.mkdir(parents=True, exist_ok=True)
    base_net = _base_of(system.depth)
    description = depth_net_description(base_net)

    digest = _base_identity(run, config)
    if (out / EXPORT_JSON).is_file():
        existing = _read_json(out)
        if existing["depth_net"] != description or existing["base"].get("sha256") != digest:
            raise ExportError(
                f"{out} holds an export of another DepthNet (architecture or base weights differ); adapters can "
                "only share a folder when they adapt the same frozen model. Choose another --output."
            )
        if adapter_name in existing["adapters"]:
            raise ExportError(f"{out} already has an adapter named {adapter_name!r}; pass another --adapter-name.")
    base_info = _export_base(run, config, out, include_base, digest)
    info: dict[str, Any] = {
        "format": EXPORT_FORMAT,
        "depth_net": description,
        "base": base_info,
        "input_size": [config.height, config.width],
        "min_depth": config.min_depth,
        "max_depth": config.max_depth,
        "adapters": {},
        "merged": {},
        "onnx": {},
    }
    if (out / EXPORT_JSON).is_file():
        existing = _read_json(out)
        info["adapters"], info["merged"] = existing["adapters"], existing["merged"]
        info["onnx"] = existing.get("onnx", {})

    folder = out / "adapters" / adapter_name
    folder.mkdir(parents=True, exist_ok=True)
    if config.adapter == "full":
        save_safetensors(folder / "depth_net.safetensors", system.depth.state_dict())
    else:
        system.depth.save_pretrained(str(folder), selected_adapters=["default"])
        if adapter_name != "default":
            _flatten_named(folder, "default")
    save_safetensors(folder / "pose_intrinsics.safetensors", system.pose.state_dict())
    info["adapters"][adapter_name] = {
        "kind": config.adapter,
        "path": f"adapters/{adapter_name}",
        "pose": f"adapters/{adapter_name}/pose_intrinsics.safetensors",
        "intrinsics": run_intrinsics(system.pose, config),
        "input_size": [config.height, config.width],
        "min_depth": config.min_depth,
        "max_depth": config.max_depth,
        "run": str(run.root),
        "step": int(state["step"]),
        "data": config.data,
        "lighting": config.lighting,
        "intrinsics_mode": config.intrinsics,
    }
    if merge:
        merged = _merged_depth_net(system.depth)
        path = out / "merged" / f"{adapter_name}.safetensors"
        save_safetensors(path, merged.state_dict(), metadata={"format": "endodac-merged-depthnet"})
        info["merged"][adapter_name] = {
            "path": f"merged/{adapter_name}.safetensors",
            "conv_neck": _neck_description(system.depth, config),
        }
    if onnx:
        from endodac_recipe.deploy import export_adapter_onnx

        info["onnx"][adapter_name] = export_adapter_onnx(merged, out, adapter_name, config, run.root)
    (out / EXPORT_JSON).write_text(json.dumps(info, indent=2))
    (out / "README.md").write_text(model_card(info, config, metrics, command))
    return out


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


def _weights_digest(path: Path) -> str:
    """sha256 of a weights file, or of every file of a weights folder (names and contents)."""
    if path.is_file():
        return _sha256(path)
    digest = hashlib.sha256()
    for item in sorted(p for p in path.rglob("*") if p.is_file()):
        digest.update(str(item.relative_to(path)).encode())
        digest.update(_sha256(item).encode())
    return digest.hexdigest()


def _base_identity(run, config: TrainConfig) -> str:
    """What identifies the frozen DepthNet of a run: the digest of its saved random base or of its weights."""
    return _weights_digest(run.base_weights if run.base_weights.is_file() else Path(config.weights))


def _export_base(run, config: TrainConfig, out: Path, include_base: bool, digest: str) -> dict[str, Any]:
    """Write (or refer to) the frozen DepthNet; an existing export's base was checked to be the same one."""
    target = out / "base" / "depth_net.safetensors"
    if run.base_weights.is_file():
        if not target.exists():
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(run.base_weights, target)
        return {"file": "base/depth_net.safetensors", "sha256": digest, "weights": None}
    weights = Path(config.weights)
    if include_base:
        if not target.exists():
            net = load_depth_anything(weights, version=config.version, vit_size=(config.vit_height, config.vit_width))
            save_safetensors(target, net.state_dict())
        return {
            "file": "base/depth_net.safetensors",
            "sha256": digest,
            "weights": str(weights),
            "version": config.version,
        }
    return {"file": None, "sha256": digest, "weights": str(weights.resolve()), "version": config.version}


def _neck_description(depth: nn.Module, config: TrainConfig) -> Optional[dict[str, Any]]:
    if config.adapter == "full" or not isinstance(depth, peft.PeftModel):
        return None
    cfg = depth.peft_config["default"]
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


def model_card(
    info: dict[str, Any], config: TrainConfig, metrics: Optional[dict[str, Any]], command: Optional[str]
) -> str:
    """The export's README.md: what it is, how it was trained, its metrics, how to reproduce and load it."""
    net, first_run = info["depth_net"], Path(info["adapters"][next(iter(info["adapters"]))]["run"])
    lines = [
        "# EndoDAC DepthNet export",
        "",
        "Self-supervised endoscopic depth (EndoDAC, MICCAI 2024): Depth Anything adapted with DV-LoRA + ConvNeck "
        "through `dvlora`, with a Pose-Intrinsics net.",
        "",
        "## Model",
        "",
        f"- DepthNet: DINOv2 {net.get('encoder_name') or 'custom'} / Depth Anything {net['version']}, "
        f"ViT input {net['vit_size']}, taps {net['layer_indices']}",
        f"- base weights: {info['base'].get('file') or info['base'].get('weights')}",
        f"- input size (H, W): {info['input_size']}; disparity range: depth {info['min_depth']}-{info['max_depth']} "
        "(model units)",
        "",
        "## Adapters",
        "",
    ]
    for name, entry in info["adapters"].items():
        lines.append(
            f"- `{name}`: {entry['kind']}, trained {entry['step']} steps on {entry['data']} "
            f"(lighting {'on' if entry['lighting'] else 'off'}, intrinsics {entry['intrinsics_mode']}); "
            f"run `{entry['run']}`"
        )
    lines += ["", "## Training configuration", "", "```yaml"]
    import yaml

    lines += [yaml.safe_dump(config.to_dict(), sort_keys=False).rstrip(), "```", ""]
    if metrics:
        lines += ["## Metrics", "", metrics.get("markdown", "```json\n" + json.dumps(metrics, indent=2) + "\n```"), ""]
    lines += [
        "## Reproduce",
        "",
        "```bash",
        command or f"python -m endodac_recipe.train --config {first_run / 'config.yaml'}",
        "```",
        "",
        "## Load",
        "",
        "```python",
        "from endodac_recipe.exporting import load_model",
        "model = load_model('path/to/this/folder', adapter='default')",
        "disparity = model.depth(images, mode='multiscale').disparities[0]",
        "```",
        "",
    ]
    if info.get("onnx"):
        from endodac_recipe.deploy import onnx_card_section

        lines += onnx_card_section(info["onnx"])
    return "\n".join(lines)


# --------------------------------------------------------------------------------------------- load
def _load_base(folder: Path, info: dict[str, Any]) -> DepthNet:
    base = info["base"]
    if base.get("file"):
        net = depth_net_from_description(info["depth_net"])
        path = _require(folder / base["file"], "the base DepthNet weights")
        _strict_load(net, _read_tensors(path), path, "DepthNet")
        return net
    weights = Path(base["weights"])
    if not weights.exists():
        raise ExportError(
            f"the export refers to the Depth Anything weights {weights}, which do not exist here; put the file there "
            "or re-export with --include-base."
        )
    if base.get("sha256") and _weights_digest(weights) != base["sha256"]:
        raise ExportError(f"{weights} is not the Depth Anything weights the adapters were trained on (sha256 differs).")
    desc = info["depth_net"]
    return load_depth_anything(
        weights,
        version=base.get("version", desc["version"]),
        vit_size=tuple(desc["vit_size"]) if desc["vit_size"] else None,
    )


def _load_pose(path: Path) -> PoseIntrinsicsNet:
    pose = PoseIntrinsicsNet()
    _strict_load(pose, _read_tensors(_require(path, "the Pose-Intrinsics weights")), path, "Pose-Intrinsics net")
    return pose.eval()


def load_export(folder: Path | str, adapter: Optional[str] = None, merged: bool = False) -> LoadedModel:
    """Load an export folder: every adapter over one frozen DepthNet (PEFT named adapters), ``adapter`` active.

    With ``merged=True`` the merged DepthNet of ``adapter`` is loaded instead (no PEFT).
    """
    folder = Path(folder)
    info = _read_json(folder)
    names = list(info["adapters"])
    if not names:
        raise ExportError(f"{folder} holds no adapter.")
    adapter = adapter or names[0]
    if adapter not in info["adapters"]:
        raise ExportError(f"no adapter {adapter!r} in {folder}; available: {', '.join(names)}.")
    if merged:
        depth = load_merged_depth_net(folder, info, adapter)
    else:
        base = _load_base(folder, info)
        depth = None
        for name in names:
            kind, path = info["adapters"][name]["kind"], folder / info["adapters"][name]["path"]
            if kind == "full":
                if len(names) > 1:
                    raise ExportError(f"{folder}: a fully fine-tuned model cannot share a folder with adapters.")
                full = _require(path / "depth_net.safetensors", "the fine-tuned DepthNet")
                _strict_load(base, _read_tensors(full), full, "DepthNet")
                depth = base
                continue
            _require(path / "adapter_config.json", f"adapter {name!r}")
            _read_tensors(_require(path / "adapter_model.safetensors", f"adapter {name!r}"))  # a damaged file, named
            if depth is None:
                depth = peft.PeftModel.from_pretrained(base, str(path), adapter_name=name)
            else:
                depth.load_adapter(str(path), adapter_name=name)
        if isinstance(depth, peft.PeftModel):
            depth.set_adapter(adapter)

    def heads(name: str, depth_model: nn.Module) -> LoadedModel:
        item = info["adapters"][name]
        return LoadedModel(
            depth=depth_model,
            pose=_load_pose(folder / item["pose"]),
            input_size=tuple(item.get("input_size", info["input_size"])),
            min_depth=float(item.get("min_depth", info["min_depth"])),
            max_depth=float(item.get("max_depth", info["max_depth"])),
            intrinsics=tuple(item["intrinsics"]) if item.get("intrinsics") else None,
            adapter=name,
            adapters=[name] if merged else names,
            source=folder,
        )

    loaded = heads(adapter, depth.eval())
    if not merged:
        loaded._switch = lambda name: heads(name, loaded.depth)
    return loaded


def load_merged_depth_net(folder: Path, info: dict[str, Any], adapter: str) -> DepthNet:
    """Build the DepthNet architecture (+ ConvNeck modules) and load a merged state dict strictly."""
    if adapter not in info.get("merged", {}):
        raise ExportError(f"{folder} has no merged model for {adapter!r}; export with --merge.")
    entry = info["merged"][adapter]
    net = depth_net_from_description(info["depth_net"])
    if entry.get("conv_neck") and entry["conv_neck"]["conv_neck_layers"]:
        dvlora.attach_conv_necks(net, dvlora.DVLoraConfig(**entry["conv_neck"]))
    path = _require(folder / entry["path"], "the merged DepthNet")
    _strict_load(net, _read_tensors(path), path, "DepthNet (with ConvNeck)")
    return net


def load_model(path: Path | str, adapter: Optional[str] = None, merged: bool = False) -> LoadedModel:
    """Load from an export folder or directly from a training run folder."""
    path = Path(path)
    if (path / EXPORT_JSON).is_file():
        return load_export(path, adapter=adapter, merged=merged)
    if (path / "config.yaml").is_file():
        from endodac_recipe.training import load_trained_system

        if adapter not in (None, "default"):
            raise ExportError(f"a training run holds one adapter ('default'), not {adapter!r}.")
        system, config, _ = load_trained_system(path)
        return model_of_run(system, config, path)
    raise ExportError(f"{path} is neither an EndoDAC export ({EXPORT_JSON}) nor a training run (config.yaml).")


def model_of_run(system: nn.Module, config: TrainConfig, run_dir: Path) -> LoadedModel:
    """A :class:`LoadedModel` over a run's networks already in memory (e.g. right after training)."""
    # From the networks themselves: the run folder's metrics.json may be an earlier (resumed) run's.
    intrinsics = run_intrinsics(system.pose, config)
    return LoadedModel(
        depth=system.depth.eval(),
        pose=system.pose.eval(),
        input_size=(config.height, config.width),
        min_depth=config.min_depth,
        max_depth=config.max_depth,
        intrinsics=tuple(intrinsics) if intrinsics else None,
        adapter="default",
        adapters=["default"],
        source=Path(run_dir),
    )


def print_sizes(folder: Path | str, stream=sys.stdout) -> None:
    """Print the size of every file of an export."""
    folder = Path(folder)
    for path in sorted(p for p in folder.rglob("*") if p.is_file()):
        print(f"  {path.relative_to(folder)}  {path.stat().st_size / 1e6:9.2f} MB", file=stream)
