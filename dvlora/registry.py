"""Registration of DV-LoRA with PEFT, without editing PEFT's files.

PEFT's own ``register_peft_method`` only accepts names that are already members of its closed
``PeftType`` enum, so an outside package writes the three lookup tables itself, under the same checks
(and the prefix-uniqueness check that ``register_peft_method`` means to make but does not: it tests
the prefix against the table's keys, not its values). No MIXED entry: PEFT's mixed models accept only
a closed list of built-in methods.
"""

from __future__ import annotations

from typing import Any


def _same_class(a: Any, b: Any) -> bool:
    # A class re-created by importlib.reload is a new object with the same module and name.
    return a is b or (
        getattr(a, "__module__", None) == getattr(b, "__module__", None)
        and getattr(a, "__qualname__", None) == getattr(b, "__qualname__", None)
    )


def register_peft_method(peft_type: Any, config_cls: type, model_cls: type, prefix: str) -> None:
    """Register a tuner with PEFT's mapping tables. Idempotent for the same classes; refuses clashes.

    Raises:
        ValueError: another method already uses ``peft_type`` or ``prefix``, or the tuner's prefix differs.
    """
    from peft.mapping import (
        PEFT_TYPE_TO_CONFIG_MAPPING,
        PEFT_TYPE_TO_PREFIX_MAPPING,
        PEFT_TYPE_TO_TUNER_MAPPING,
    )

    if getattr(model_cls, "prefix", None) != prefix:
        raise ValueError(f"{model_cls.__name__}.prefix is {getattr(model_cls, 'prefix', None)!r}, expected {prefix!r}")
    existing_config = PEFT_TYPE_TO_CONFIG_MAPPING.get(peft_type)
    existing_tuner = PEFT_TYPE_TO_TUNER_MAPPING.get(peft_type)
    ours = (
        existing_config is not None
        and _same_class(existing_config, config_cls)
        and existing_tuner is not None
        and _same_class(existing_tuner, model_cls)
    )
    if not ours and (existing_config is not None or existing_tuner is not None):
        other = existing_config or existing_tuner
        raise ValueError(
            "Cannot register DV-LoRA: PEFT already has a method called "
            f"{str(getattr(peft_type, 'value', peft_type))!r} "
            f"({other.__module__}.{other.__qualname__})."
        )
    for other_type, other_prefix in PEFT_TYPE_TO_PREFIX_MAPPING.items():
        if other_prefix == prefix and other_type != peft_type:
            raise ValueError(
                f"Cannot register DV-LoRA: the parameter prefix {prefix!r} is already used by PEFT method "
                f"{str(getattr(other_type, 'value', other_type))!r}."
            )
    PEFT_TYPE_TO_CONFIG_MAPPING[peft_type] = config_cls
    PEFT_TYPE_TO_TUNER_MAPPING[peft_type] = model_cls
    PEFT_TYPE_TO_PREFIX_MAPPING[peft_type] = prefix
