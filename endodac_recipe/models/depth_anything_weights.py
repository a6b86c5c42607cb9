"""Strict loading of Depth Anything v1 / v2 weights into :class:`~endodac_recipe.models.DepthNet`.

Accepted inputs (no download; layouts of LiheYoung/Depth-Anything, DepthAnything/Depth-Anything-V2 and
transformers ``models/depth_anything/``):

- an official ``depth_anything_vit{s,b,l}14.pth`` (v1) or ``depth_anything_v2_vit{s,b,l}.pth`` (v2):
  a plain state dict with ``pretrained.*`` and ``depth_head.*`` keys, read with ``weights_only=True``;
- the v1 ``PyTorchModelHubMixin`` save: a folder with ``config.json`` (``encoder``, ``features``,
  ``out_channels``) and ``model.safetensors`` (or ``pytorch_model.bin``), or that weights file alone;
- a transformers ``DepthAnythingForDepthEstimation`` folder (``config.json`` + ``model.safetensors``,
  possibly sharded), with the on-disk (legacy) attention names or the transformers-5 in-memory ones.

Official v1 and v2 files have the same keys and shapes, so the version (which blocks feed the
DPT head) must come from the caller, except for the HF layout, whose ``backbone_config.out_indices``
states it. The size is inferred from the tensor shapes. Every key is accounted for: a file that does
not match the model exactly raises :class:`CheckpointMismatchError` naming the keys.
"""

from __future__ import annotations

import json
import pickle
import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path

import safetensors.torch
import torch

from endodac_recipe.models.depth_net import (
    ENCODERS,
    DepthNet,
    DepthNetConfig,
    EncoderSpec,
    Version,
    default_layer_indices,
)

_SHOW = 8  # keys listed per category in an error message
_DECODER_PREFIX = "depth_head.conv_depth_"  # EndoDAC decoders: not part of Depth Anything checkpoints
_MASK_TOKEN = "pretrained.mask_token"  # DINOv2's masked-modelling token: stored, unused at inference


class CheckpointMismatchError(ValueError):
    """A checkpoint whose keys or shapes do not match the model; lists the first few keys of each kind."""

    def __init__(
        self,
        source: str,
        target: str,
        missing: list[str],
        unexpected: list[str],
        mismatched: list[tuple[str, tuple[int, ...], tuple[int, ...]]],
        hint: str = "",
    ) -> None:
        self.missing, self.unexpected, self.mismatched = missing, unexpected, mismatched
        parts = [f"{source} does not match {target}:"]
        if missing:
            parts.append(f"{len(missing)} missing key(s): {_head(missing)}")
        if unexpected:
            parts.append(f"{len(unexpected)} unexpected key(s): {_head(unexpected)}")
        if mismatched:
            shown = [f"{k} (file {list(a)}, model {list(b)})" for k, a, b in mismatched[:_SHOW]]
            more = f" ... and {len(mismatched) - _SHOW} more" if len(mismatched) > _SHOW else ""
            parts.append(f"{len(mismatched)} shape mismatch(es): {', '.join(shown)}{more}")
        if hint:
            parts.append(hint)
        super().__init__("\n  ".join(parts))


def _head(keys: list[str]) -> str:
    more = f" ... and {len(keys) - _SHOW} more" if len(keys) > _SHOW else ""
    return ", ".join(keys[:_SHOW]) + more


# --------------------------------------------------------------------------- reading files


@dataclass
class _RawCheckpoint:
    state_dict: dict[str, torch.Tensor]
    hf_config: dict | None  # transformers config.json, when the folder is an HF save
    is_mixin: bool  # a v1 PyTorchModelHubMixin folder (v1 is the only version published that way)
    name: str


def _read_tensors(path: Path) -> dict[str, torch.Tensor]:
    if path.suffix == ".safetensors":
        try:
            return safetensors.torch.load_file(str(path), device="cpu")
        except (safetensors.SafetensorError, OSError) as error:
            raise ValueError(
                f"{path} is not a Depth Anything checkpoint: not a readable safetensors file ({error})."
            ) from None
    try:
        obj = torch.load(str(path), map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as error:
        if "global" in str(error).lower():  # weights_only refused a class or function the file names
            raise ValueError(
                f"{path} holds objects other than tensors and was not unpickled for safety (loading it could run "
                "code); a Depth Anything checkpoint is a plain state dict of tensors."
            ) from None
        raise ValueError(f"{path} is not a Depth Anything checkpoint: not a file written by torch.save.") from None
    except (RuntimeError, EOFError, OSError) as error:  # e.g. a truncated zip archive
        first_line = (str(error).splitlines() or [type(error).__name__])[0]
        raise ValueError(
            f"{path} is not a Depth Anything checkpoint: not a readable torch file ({first_line})."
        ) from None
    if not isinstance(obj, Mapping):  # a bad file is bad input (ValueError), as for every other file check
        raise ValueError(
            f"{path} is not a Depth Anything checkpoint: it holds a {type(obj).__name__}, not a state dict."
        )  # noqa: TRY004
    for wrapper in ("model", "state_dict"):
        if wrapper in obj and isinstance(obj[wrapper], Mapping):
            raise ValueError(
                f"{path} wraps its weights in {{'{wrapper}': ...}} (a training checkpoint, not a released "
                f"Depth Anything file): save obj['{wrapper}'] on its own and load that"
            )
    bad = [k for k, v in obj.items() if not isinstance(v, torch.Tensor)]
    if bad:
        raise ValueError(
            f"{path} is not a Depth Anything checkpoint: non-tensor entries {bad[:_SHOW]}; expected a plain state dict."
        )
    return dict(obj)


def _read_folder_weights(folder: Path) -> dict[str, torch.Tensor]:
    index = folder / "model.safetensors.index.json"
    if index.is_file():
        shards = sorted(set(json.loads(index.read_text())["weight_map"].values()))
        out: dict[str, torch.Tensor] = {}
        for shard in shards:
            out.update(_read_tensors(folder / shard))
        return out
    for name in ("model.safetensors", "pytorch_model.bin"):
        if (folder / name).is_file():
            return _read_tensors(folder / name)
    raise FileNotFoundError(f"{folder} has no model.safetensors, model.safetensors.index.json or pytorch_model.bin")


def _read_checkpoint(path: str | Path) -> _RawCheckpoint:
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no Depth Anything checkpoint at {path}")
    if path.is_file():
        return _RawCheckpoint(_read_tensors(path), None, False, str(path))
    config_path = path / "config.json"
    config = json.loads(config_path.read_text()) if config_path.is_file() else {}
    weights = _read_folder_weights(path)
    if config.get("model_type") == "depth_anything" or "backbone_config" in config:
        return _RawCheckpoint(weights, config, False, str(path))
    return _RawCheckpoint(weights, None, "encoder" in config, str(path))


# --------------------------------------------------------------------------- layout and size


def _layout(keys: set[str], name: str) -> str:
    if any(k.startswith("pretrained.") for k in keys) and any(k.startswith("depth_head.") for k in keys):
        return "official"
    if any(k.startswith("backbone.embeddings.") for k in keys) and any(k.startswith("neck.") for k in keys):
        return "hf"
    sample = sorted(keys)[:4]
    hint = ""
    if any(k.startswith("module.") for k in keys):
        hint = " Its keys start with 'module.' (a DataParallel save): strip that prefix first."
    elif any(k.startswith("encoder.") for k in keys):
        hint = " Its keys start with 'encoder.' (an EndoDAC training save): rename 'encoder.' to 'pretrained.'."
    raise ValueError(
        f"{name} is neither an official Depth Anything state dict (pretrained.* + depth_head.*) nor a "
        f"transformers DepthAnythingForDepthEstimation one (backbone.* + neck.* + head.*); first keys: {sample}.{hint}"
    )


def _need(sd: Mapping[str, torch.Tensor], key: str, name: str) -> torch.Tensor:
    if key not in sd:
        raise CheckpointMismatchError(name, "a Depth Anything layout", [key], [], [], "cannot infer the model size")
    return sd[key]


def _spec_from_shapes(
    embed_dim: int, depth: int, features: int, out_channels: tuple[int, int, int, int], num_heads: int | None
) -> EncoderSpec:
    for spec in ENCODERS.values():
        same = (spec.embed_dim, spec.depth, spec.features, spec.out_channels) == (
            embed_dim,
            depth,
            features,
            out_channels,
        )
        if same and num_heads in (None, spec.num_heads):
            return spec
    # Heads are not visible in the shapes; every released DINOv2 uses head_dim 64.
    heads = num_heads if num_heads is not None else max(1, embed_dim // 64)
    return EncoderSpec("custom", embed_dim, depth, heads, features, out_channels)


def _official_spec(sd: Mapping[str, torch.Tensor], name: str, num_heads: int | None) -> EncoderSpec:
    embed_dim = int(_need(sd, "pretrained.cls_token", name).shape[-1])
    blocks = [int(m.group(1)) for k in sd if (m := re.match(r"pretrained\.blocks\.(\d+)\.", k))]
    if not blocks:
        raise CheckpointMismatchError(name, "a DINOv2 backbone", ["pretrained.blocks.0.*"], [], [])
    features = int(_need(sd, "depth_head.scratch.layer1_rn.weight", name).shape[0])
    out_ch = tuple(int(_need(sd, f"depth_head.projects.{k}.weight", name).shape[0]) for k in range(4))
    return _spec_from_shapes(embed_dim, max(blocks) + 1, features, out_ch, num_heads)  # type: ignore[arg-type]


def _hf_out_indices(backbone: Mapping, name: str) -> list[int]:
    if backbone.get("out_indices") is not None:
        return [int(i) for i in backbone["out_indices"]]
    feats = backbone.get("out_features")
    if feats and all(re.fullmatch(r"stage\d+", f) for f in feats):
        return [int(f[5:]) for f in feats]
    raise ValueError(f"{name}/config.json: backbone_config has neither out_indices nor out_features")


def _hf_spec_and_taps(config: Mapping, name: str, num_heads: int | None) -> tuple[EncoderSpec, tuple[int, ...]]:
    backbone = config.get("backbone_config")
    if not isinstance(backbone, Mapping) or backbone.get("model_type") != "dinov2":
        raise ValueError(f"{name}/config.json: expected a DINOv2 backbone_config, got {backbone!r:.200}")
    checks = {
        "depth_estimation_type": (config.get("depth_estimation_type", "relative"), "relative"),
        "patch_size": (config.get("patch_size", 14), 14),
        "head_hidden_size": (config.get("head_hidden_size", 32), 32),
        "reassemble_factors": (list(config.get("reassemble_factors", [4, 2, 1, 0.5])), [4, 2, 1, 0.5]),
        "backbone_config.apply_layernorm": (backbone.get("apply_layernorm", True), True),
        "backbone_config.use_swiglu_ffn": (backbone.get("use_swiglu_ffn", False), False),
        "backbone_config.hidden_act": (backbone.get("hidden_act", "gelu"), "gelu"),
        "backbone_config.mlp_ratio": (backbone.get("mlp_ratio", 4), 4),
    }
    for field, (got, want) in checks.items():
        if got != want:
            raise ValueError(
                f"{name}/config.json: {field}={got!r}, but DepthNet implements the released relative "
                f"Depth Anything ({field}={want!r})"
            )
    heads = int(backbone["num_attention_heads"]) if num_heads is None else num_heads
    spec = _spec_from_shapes(
        int(backbone["hidden_size"]),
        int(backbone["num_hidden_layers"]),
        int(config["fusion_hidden_size"]),
        tuple(int(c) for c in config["neck_hidden_sizes"]),  # type: ignore[arg-type]
        heads,
    )
    # HF stage k is the output of block k - 1 (stage 0 is the embeddings).
    taps = tuple(i - 1 for i in _hf_out_indices(backbone, name))
    return spec, taps


# --------------------------------------------------------------------------- key mapping

# Official key -> the file keys it is built from, and how. Identity for the official layout.
_Source = tuple[tuple[str, ...], Callable[[list[torch.Tensor]], torch.Tensor]]


def _single(t: list[torch.Tensor]) -> torch.Tensor:
    return t[0]


def _concat_rows(t: list[torch.Tensor]) -> torch.Tensor:
    return torch.cat(t, dim=0)  # DINOv2's fused qkv rows are [q; k; v]


_HF_BLOCK = [
    (r"norm1\.(weight|bias)", r"norm1.\1"),
    (r"ls1\.gamma", "layer_scale1.lambda1"),
    (r"norm2\.(weight|bias)", r"norm2.\1"),
    (r"mlp\.(fc1|fc2)\.(weight|bias)", r"mlp.\1.\2"),
    (r"ls2\.gamma", "layer_scale2.lambda1"),
]
_HF_HEAD = [
    (r"projects\.(\d)\.(weight|bias)", r"neck.reassemble_stage.layers.\1.projection.\2"),
    (r"resize_layers\.(\d)\.(weight|bias)", r"neck.reassemble_stage.layers.\1.resize.\2"),
    (r"scratch\.output_conv1\.(weight|bias)", r"head.conv1.\1"),
    (r"scratch\.output_conv2\.0\.(weight|bias)", r"head.conv2.\1"),
    (r"scratch\.output_conv2\.2\.(weight|bias)", r"head.conv3.\1"),
]
_HF_EMBED = {
    "pretrained.cls_token": "backbone.embeddings.cls_token",
    "pretrained.pos_embed": "backbone.embeddings.position_embeddings",
    "pretrained.mask_token": "backbone.embeddings.mask_token",
    "pretrained.patch_embed.proj.weight": "backbone.embeddings.patch_embeddings.projection.weight",
    "pretrained.patch_embed.proj.bias": "backbone.embeddings.patch_embeddings.projection.bias",
    "pretrained.norm.weight": "backbone.layernorm.weight",
    "pretrained.norm.bias": "backbone.layernorm.bias",
}


def _hf_source(key: str, v5_names: bool) -> _Source:
    """The HF key(s) an official key comes from: transformers' ``convert_depth_anything_to_hf.py`` renames in
    reverse (q, k, v rows concatenated into qkv), with the on-disk or the transformers-5 attention names."""
    if key in _HF_EMBED:
        return (_HF_EMBED[key],), _single
    if m := re.fullmatch(r"pretrained\.blocks\.(\d+)\.(.+)", key):
        layer, rest = f"backbone.encoder.layer.{m.group(1)}.", m.group(2)
        if m2 := re.fullmatch(r"attn\.qkv\.(weight|bias)", rest):
            names = ("q_proj", "k_proj", "v_proj") if v5_names else ("query", "key", "value")
            pre = "attention." if v5_names else "attention.attention."
            return tuple(f"{layer}{pre}{n}.{m2.group(1)}" for n in names), _concat_rows
        if m2 := re.fullmatch(r"attn\.proj\.(weight|bias)", rest):
            out = "attention.o_proj" if v5_names else "attention.output.dense"
            return (f"{layer}{out}.{m2.group(1)}",), _single
        for pattern, repl in _HF_BLOCK:
            if re.fullmatch(pattern, rest):
                return (layer + re.sub(pattern, repl, rest),), _single
    if m := re.fullmatch(r"depth_head\.(.+)", key):
        rest = m.group(1)
        if m2 := re.fullmatch(r"scratch\.layer(\d)_rn\.weight", rest):
            return (f"neck.convs.{int(m2.group(1)) - 1}.weight",), _single
        if m2 := re.fullmatch(r"scratch\.refinenet(\d)\.(.+)", rest):
            # HF runs the fusion stage coarsest first: refinenet r is fusion layer 4 - r.
            fusion = f"neck.fusion_stage.layers.{4 - int(m2.group(1))}."
            inner = re.sub(r"^out_conv\.", "projection.", m2.group(2))
            inner = re.sub(r"^resConfUnit(\d)\.conv(\d)\.", r"residual_layer\1.convolution\2.", inner)
            return (fusion + inner,), _single
        for pattern, repl in _HF_HEAD:
            if re.fullmatch(pattern, rest):
                return (re.sub(pattern, repl, rest),), _single
    raise KeyError(f"no transformers counterpart known for {key}")


# --------------------------------------------------------------------------- strict loading


def _convert_strict(
    file_sd: Mapping[str, torch.Tensor],
    net: DepthNet,
    source: Callable[[str], _Source],
    name: str,
) -> dict[str, torch.Tensor]:
    """Map every file key onto the net (plus the dropped mask token); raise on any leftover or gap."""
    model_sd = net.state_dict()
    dim = net.config.spec.embed_dim
    targets: dict[str, tuple[int, ...]] = {k: tuple(v.shape) for k, v in model_sd.items()}
    targets[_MASK_TOKEN] = (1, dim)
    decoder_keys = {k for k in targets if k.startswith(_DECODER_PREFIX)}
    sources = {k: source(k) for k in targets}
    # The EndoDAC decoders are new: a Depth Anything file lacks them. Load them only if all are there.
    decoders_in_file = [k for k in decoder_keys if all(s in file_sd for s in sources[k][0])]
    optional = decoder_keys if not decoders_in_file else set()

    missing, mismatched, used = [], [], set()
    converted: dict[str, torch.Tensor] = {}
    for key, (src, combine) in sources.items():
        if key in optional:
            continue
        absent = [s for s in src if s not in file_sd]
        # A present q while k is absent is still accounted for: only k is reported.
        used.update(s for s in src if s in file_sd)
        if absent:
            missing.extend(absent)
            continue
        tensor = combine([file_sd[s] for s in src])
        if tuple(tensor.shape) != targets[key]:
            mismatched.append(("+".join(src), tuple(tensor.shape), targets[key]))
            continue
        converted[key] = tensor
    unexpected = sorted(set(file_sd) - used)
    if missing or unexpected or mismatched:
        spec = net.config.spec
        raise CheckpointMismatchError(
            name,
            f"DepthNet({spec.name}: D={spec.embed_dim}, L={spec.depth}, F={spec.features})",
            sorted(missing),
            unexpected,
            mismatched,
            hint="A key may be renamed or dropped, or the file is of another size or layout.",
        )
    del converted[_MASK_TOKEN]
    return converted


def load_depth_anything(
    path: str | Path,
    version: Version | None = None,
    *,
    layer_indices: tuple[int, int, int, int] | None = None,
    num_heads: int | None = None,
    **config: object,
) -> DepthNet:
    """Build a :class:`DepthNet` from released Depth Anything weights, strictly.

    Args:
        path: an official v1/v2 ``.pth`` file, a v1 mixin folder or ``model.safetensors``, or a
            transformers ``DepthAnythingForDepthEstimation`` folder.
        version: "v1" (the last four blocks feed the head) or "v2" (2, 5, 8, 11 / 4, 11, 17, 23).
            Required for official files, whose keys are the same in both versions; a mixin folder
            defaults to "v1"; an HF folder reads its taps from ``backbone_config.out_indices`` (a
            given version must agree with them).
        layer_indices: explicit taps instead of ``version`` (e.g. for a custom size).
        num_heads: attention heads, when the shapes cannot tell (default ``embed_dim // 64``, as in
            every released DINOv2; an HF config states it).
        **config: other :class:`DepthNetConfig` fields, e.g. ``vit_size=(518, 518)``.

    The EndoDAC decoders (``depth_head.conv_depth_*``) stay at their random init unless the file
    carries all of them. The pretrained ViT's LayerScale, biases and positional embedding are read
    as stored; ``pretrained.mask_token`` is checked and dropped (it is unused at inference).

    Raises:
        CheckpointMismatchError: missing, unexpected or mis-shaped keys (first few of each, and counts).
        ValueError: the version is needed but not given, or contradicts the file.
    """
    clash = sorted({"encoder", "version", "layer_indices"} & set(config))
    if clash:
        raise TypeError(f"load_depth_anything infers {clash} from the file; pass version/layer_indices as arguments")
    raw = _read_checkpoint(path)
    sd, name = raw.state_dict, raw.name
    layout = _layout(set(sd), name)
    if layout == "hf":
        if raw.hf_config is None:
            raise ValueError(
                f"{name} has transformers keys but no config.json beside it: pass the folder, not the file"
            )
        spec, taps = _hf_spec_and_taps(raw.hf_config, name, num_heads)
        if version is not None and default_layer_indices(spec.depth, version) != taps:
            raise ValueError(
                f"{name} taps blocks {list(taps)} (config out_indices), which is not Depth Anything {version}"
            )
        if layer_indices is not None and tuple(layer_indices) != taps:
            raise ValueError(f"{name} taps blocks {list(taps)} (config out_indices), not {list(layer_indices)}")
        # A label only: the explicit taps below decide which blocks feed the head.
        version = "v1" if taps == default_layer_indices(spec.depth, "v1") else "v2"
        layer_indices = taps  # type: ignore[assignment]
        v5_names = any(".attention.q_proj." in k for k in sd)

        def source(key: str) -> _Source:
            if key.startswith(_DECODER_PREFIX):
                return (key,), _single
            return _hf_source(key, v5_names)

    else:
        spec = _official_spec(sd, name, num_heads)
        if version is None and layer_indices is None:
            if not raw.is_mixin:
                raise ValueError(
                    f"{name}: official Depth Anything v1 and v2 checkpoints have identical keys, so the "
                    "version cannot be read from the file: pass version='v1' (taps the last four blocks) "
                    "or version='v2' (taps 2, 5, 8, 11 / 4, 11, 17, 23)"
                )
            version = "v1"  # the PyTorchModelHubMixin release exists for v1 only

        def source(key: str) -> _Source:
            return (key,), _single

    net = _uninitialised_depth_net(
        DepthNetConfig(encoder=spec, version=version or "v1", layer_indices=layer_indices, **config)  # type: ignore[arg-type]
    )
    converted = _convert_strict(sd, net, source, name)
    if not any(k.startswith(_DECODER_PREFIX) for k in converted):
        net.depth_head.reset_decoders()
        converted.update({k: v for k, v in net.state_dict().items() if k.startswith(_DECODER_PREFIX)})
    net.load_state_dict(converted, strict=True)
    return net


def _uninitialised_depth_net(config: DepthNetConfig) -> DepthNet:
    """A DepthNet with allocated but uninitialised weights, for a strict load that overwrites them all.

    Skipping the random init saves seconds for ViT-L; the loader then strictly fills every
    persistent tensor, the decoders are re-initialised if the file lacks them, and the only
    non-persistent buffers (the ImageNet constants) are refilled here.
    """
    with torch.device("meta"):
        net = DepthNet(config)
    net.to_empty(device="cpu")
    constants = {n for n, _ in net.named_buffers()} - set(net.state_dict())
    if constants != {"pixel_mean", "pixel_std"}:
        raise RuntimeError(f"DepthNet has unexpected non-persistent buffers {sorted(constants)}; update the loader")
    net.reset_constants()
    return net


def depth_anything_state_dict(net: DepthNet, include_decoders: bool = False) -> dict[str, torch.Tensor]:
    """The net's weights in the official Depth Anything layout (``pretrained.*`` + ``depth_head.*``).

    A zero ``pretrained.mask_token`` is added so the result loads into the official model classes;
    the EndoDAC decoders are left out unless ``include_decoders``.
    """
    sd = {
        k: v.detach().clone()
        for k, v in net.state_dict().items()
        if include_decoders or not k.startswith(_DECODER_PREFIX)
    }
    sd[_MASK_TOKEN] = torch.zeros(1, net.config.spec.embed_dim, dtype=net.pretrained.cls_token.dtype)
    return sd
