"""The DV-LoRA tuner: finds the target linear layers and ConvNeck blocks and swaps in the adapted layers."""

from __future__ import annotations

from typing import Any, Optional

import torch
from peft.tuners.tuners_utils import BaseTuner, BaseTunerLayer
from peft.utils.error import NoMatchingPeftModuleError
from torch import nn

from .backbone import ViTBackbone, find_vit_backbone, require_vit_backbone
from .config import DVLoraConfig, default_conv_neck_layers
from .convneck import (
    NECK_ATTR,
    NECK_DICT,
    ConvNeckLayer,
    ConvNeckResidual,
    attach_neck_hook,
    bottleneck_width,
    detach_neck_hook,
    ensure_grid_tracker,
    remove_grid_tracker,
)
from .layer import DVLoraLayer, DVLoraTunerLayer, Linear

_SHOW = 12  # how many names an error message lists before it summarises


def _list_names(names: list[str]) -> str:
    shown = ", ".join(names[:_SHOW])
    more = f", ... ({len(names)} in all)" if len(names) > _SHOW else f" ({len(names)} in all)"
    return shown + more


class DVLoraModel(BaseTuner):
    """Creates a DV-LoRA model (EndoDAC's DV-LoRA + ConvNeck) from a pretrained ViT.

    Use it through PEFT after ``import dvlora``::

        import dvlora, timm
        from peft import get_peft_model
        vit = timm.create_model("vit_small_patch14_dinov2", pretrained=False, dynamic_img_size=True)
        model = get_peft_model(vit, dvlora.DVLoraConfig(r=4))

    The target modules default to the MLP linears (fc1, fc2) of every block of the ViT found in the model,
    and ConvNeck blocks default to four evenly spaced blocks ending at the last. Both are resolved into
    explicit values in the adapter config, so a saved adapter records exactly what it adapted.
    """

    prefix: str = "dvlora_"
    tuner_layer_cls = DVLoraTunerLayer
    target_module_mapping: dict[str, list[str]] = {}
    uses_shared_state: bool = False

    # ----------------------------------------------------------------- configuration and matching
    def _resolve_config(self, config: DVLoraConfig, model: nn.Module) -> Optional[ViTBackbone]:
        """Fill the model-dependent defaults of ``config`` in place and return the ViT (if any)."""
        backbone = find_vit_backbone(model)
        if config.target_modules is None:
            if backbone is None:
                linears = [n for n, m in model.named_modules() if isinstance(m, nn.Linear)]
                raise NoMatchingPeftModuleError(
                    "DVLoraConfig(target_modules=None) adapts the MLP linears of a ViT's blocks, but no ViT (timm "
                    f"VisionTransformer, DINOv2 layout, transformers Dinov2) was found in {type(model).__name__}. "
                    f"Pass target_modules=[...]; linear layers found: {_list_names(linears) if linears else 'none'}."
                )
            names = backbone.mlp_linear_names()
            if config.layers_to_transform is not None:
                wanted = (
                    {config.layers_to_transform}
                    if isinstance(config.layers_to_transform, int)
                    else set(config.layers_to_transform)
                )
                names = [
                    n
                    for i, path in enumerate(backbone.block_paths)
                    if i in wanted
                    for n in names
                    if n.startswith(path + ".")
                ]
            if not names:
                raise NoMatchingPeftModuleError(
                    f"No MLP linear layers were found in the blocks of the {backbone.family} ViT at "
                    f"'{backbone.path or '<root>'}'. Pass target_modules=[...]."
                )
            config.target_modules = set(names)
        elif config.layers_to_transform is not None and config.layers_pattern is None and backbone is not None:
            # PEFT reads the block index after `layers_pattern`; without it, it guesses from the first number.
            config.layers_pattern = backbone.block_container

        if config.conv_neck_layers is None:
            backbone = backbone or require_vit_backbone(model, "ConvNeck (on by default)")
            config.conv_neck_layers = default_conv_neck_layers(backbone.num_blocks)
        elif config.conv_neck_layers:
            backbone = backbone or require_vit_backbone(model, "ConvNeck")
            last = max(config.conv_neck_layers)
            if last >= backbone.num_blocks:
                raise ValueError(
                    f"DVLoraConfig.conv_neck_layers has block index {last}, but the model has {backbone.num_blocks} "
                    f"transformer blocks (valid indices 0..{backbone.num_blocks - 1})."
                )
        return backbone

    def _prepare_adapter_config(self, peft_config: DVLoraConfig, model_config: dict) -> DVLoraConfig:
        # Defaults depend on the module tree, not on a transformers model type: `_resolve_config` filled them.
        if peft_config.target_modules is None:
            raise ValueError("DVLoraConfig.target_modules was not resolved; this is a dvlora bug, please report it.")
        return peft_config

    def _check_targets(self, config: DVLoraConfig, model: nn.Module) -> None:
        """Fail before any module is replaced: no target matched, or a target is not an nn.Linear."""
        matched: list[tuple[str, nn.Module]] = []
        linears: list[str] = []
        for name, module in model.named_modules():
            if not name or self.prefix in name or ".base_layer" in name:
                continue
            base = module.get_base_layer() if isinstance(module, BaseTunerLayer) else module
            if isinstance(base, nn.Linear):
                linears.append(name)
            result = self._check_target_module_exists(config, name)
            if result:  # an excluded module is falsy
                matched.append((name, base))
        if not matched:
            raise NoMatchingPeftModuleError(
                f"DV-LoRA: target_modules={sorted(config.target_modules) if isinstance(config.target_modules, set) else config.target_modules!r} "
                f"matched no module of {type(model).__name__}. Linear layers found: "
                f"{_list_names(linears) if linears else 'none'}."
            )
        wrong = [f"{name} ({type(base).__name__})" for name, base in matched if not isinstance(base, nn.Linear)]
        if wrong:
            raise TypeError(
                f"Target module {', '.join(wrong[:_SHOW])}{' ...' if len(wrong) > _SHOW else ''} is not supported: "
                "DV-LoRA adapts torch.nn.Linear layers only. "
                "Narrow target_modules to linear layers."
            )

    # -------------------------------------------------------------------------------- injection
    def inject_adapter(
        self,
        model: nn.Module,
        adapter_name: str,
        autocast_adapter_dtype: bool = True,
        low_cpu_mem_usage: bool = False,
        state_dict: Optional[dict[str, torch.Tensor]] = None,
    ) -> None:
        """Inject the linear adapters (PEFT's machinery), then the ConvNeck blocks of ``adapter_name``.

        Overridden rather than done in an injection hook because PEFT runs its hooks only once, in
        ``BaseTuner.__init__``, while ``add_adapter`` / ``load_adapter`` call ``inject_adapter`` directly.
        """
        config: DVLoraConfig = self.peft_config[adapter_name]
        backbone = self._resolve_config(config, model)
        if state_dict is None:
            self._check_targets(config, model)
        super().inject_adapter(
            model,
            adapter_name,
            autocast_adapter_dtype=autocast_adapter_dtype,
            low_cpu_mem_usage=low_cpu_mem_usage,
            state_dict=state_dict,
        )
        if config.conv_neck_layers:
            assert backbone is not None  # _resolve_config required it
            self._inject_conv_necks(backbone, adapter_name, config, autocast_adapter_dtype)

    def _inject_conv_necks(
        self, backbone: ViTBackbone, adapter_name: str, config: DVLoraConfig, autocast_adapter_dtype: bool
    ) -> None:
        grid = ensure_grid_tracker(backbone.patch_conv)
        bottleneck = bottleneck_width(backbone.embed_dim, config.conv_neck_ratio)
        reference = backbone.patch_conv.weight
        if autocast_adapter_dtype and reference.dtype in (torch.float16, torch.bfloat16):
            reference = reference.float()  # like PEFT's adapter dtype autocast: adapter weights stay fp32
        for index in config.conv_neck_layers:
            block = backbone.blocks[index]
            holder = block._modules.get(NECK_ATTR)
            if holder is None:
                if hasattr(block, NECK_ATTR):
                    raise ValueError(
                        f"Cannot add a ConvNeck to {backbone.block_paths[index]}: it already has an attribute "
                        f"'{NECK_ATTR}'."
                    )
                holder = ConvNeckLayer(backbone.embed_dim, backbone.num_prefix_tokens, grid)
                holder.train(block.training)
                block.add_module(NECK_ATTR, holder)
                attach_neck_hook(block)
            elif not isinstance(holder, ConvNeckLayer):
                raise ValueError(
                    f"{backbone.block_paths[index]}.{NECK_ATTR} is a {type(holder).__name__} (a merged ConvNeck?); "
                    "add adapters to the unmerged model instead."
                )
            holder.update_layer(
                adapter_name,
                bottleneck,
                config.conv_neck_kernel_size,
                reference,
                active_adapters=self.active_adapters,
                inference_mode=config.inference_mode,
            )
            holder.dvlora_neck[adapter_name].train(block.training and not config.inference_mode)

    def _create_and_replace(
        self,
        peft_config: DVLoraConfig,
        adapter_name: str,
        target: nn.Module,
        target_name: str,
        parent: nn.Module,
        current_key: str,
        parameter_name: Optional[str] = None,
        **optional_kwargs: Any,
    ) -> None:
        kwargs = {
            "r": peft_config.r,
            "lora_alpha": peft_config.lora_alpha,
            "lora_dropout": peft_config.lora_dropout,
            "init_weights": peft_config.init_weights,
        }
        if isinstance(target, DVLoraLayer):
            target.update_layer(adapter_name, inference_mode=peft_config.inference_mode, **kwargs)
            return
        base = target.get_base_layer() if isinstance(target, BaseTunerLayer) else target
        if not isinstance(base, nn.Linear):
            raise TypeError(
                f"Target module {current_key} ({type(base).__name__}) is not supported: DV-LoRA adapts torch.nn.Linear "
                "layers only."
            )
        new_module = Linear(target, adapter_name, **kwargs)
        if adapter_name not in self.active_adapters:
            new_module.requires_grad_(False)  # an added adapter is inactive and frozen until set_adapter
        self._replace_module(parent, target_name, new_module, target)

    # ------------------------------------------------------------------------- unload and merge
    def _unload_and_optionally_merge(
        self,
        merge: bool = True,
        progressbar: bool = False,
        safe_merge: bool = False,
        adapter_names: Optional[list[str]] = None,
    ) -> nn.Module:
        """PEFT merges/unloads the linear layers; then each ConvNeck holder is replaced.

        With ``merge``: by a plain :class:`ConvNeckResidual` holding the necks of the merged adapters (so the
        returned model computes what the adapted model did). Without: removed, hooks included.
        """
        model = super()._unload_and_optionally_merge(
            merge=merge, progressbar=progressbar, safe_merge=safe_merge, adapter_names=adapter_names
        )
        holders = [(name, module) for name, module in model.named_modules() if isinstance(module, ConvNeckLayer)]
        chosen = adapter_names if adapter_names is not None else self.active_adapters
        for name, holder in holders:
            block = model.get_submodule(name.rpartition(".")[0]) if "." in name else model
            del block._modules[NECK_ATTR]
            necks = [holder.dvlora_neck[a] for a in chosen if a in holder.dvlora_neck] if merge else []
            if necks:
                block.add_module(NECK_ATTR, ConvNeckResidual(necks, holder.num_prefix_tokens, holder.grid))
            else:
                detach_neck_hook(block)
        if not any(isinstance(m, ConvNeckResidual) for m in model.modules()):
            for module in model.modules():
                if isinstance(module, nn.Conv2d):
                    remove_grid_tracker(module)
        return model

    # ------------------------------------------------------------------------------- state dicts
    @classmethod
    def _remove_adapter_name_from_key(cls, key: str, adapter_name: str) -> str:
        # `...conv_neck.dvlora_neck.<adapter>.conv1.weight`: PEFT only strips the adapter name when it is
        # the last or second-to-last part of a key, so ConvNeck keys are handled here.
        marker = f".{NECK_DICT}.{adapter_name}."
        if marker in key:
            return key.replace(marker, f".{NECK_DICT}.", 1)
        return super()._remove_adapter_name_from_key(key, adapter_name)

    @classmethod
    def _remap_adapter_state_dict_for_load(
        cls, model: nn.Module, config: DVLoraConfig, adapter_name: str, state_dict: dict[str, torch.Tensor]
    ) -> dict[str, torch.Tensor]:
        remapped = super()._remap_adapter_state_dict_for_load(model, config, adapter_name, state_dict)
        # A shape mismatch here means the adapter was trained for another base model: say which layer.
        model_state = model.state_dict()
        for key, value in remapped.items():
            target = model_state.get(key)
            if target is not None and target.shape != value.shape:
                layer = key.split(f".{cls.prefix}", 1)[0].removeprefix("base_model.model.")
                raise ValueError(
                    f"DV-LoRA adapter does not fit this model: '{key}' (layer '{layer}') has shape "
                    f"{tuple(value.shape)} in the checkpoint but {tuple(target.shape)} in the model. The adapter was "
                    "trained for a base model of another size or rank; load it into the base it was trained on."
                )
        return remapped
