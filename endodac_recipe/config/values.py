"""Option values of a training configuration: their types checked, YAML read with YAML 1.2 booleans.

Torch-free (``--help`` imports it). :class:`~endodac_recipe.config.TrainConfig` is built from what these give.
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Any, Literal, get_args, get_origin

import yaml

__all__ = ["OptionTypeError", "checked_option", "read_options"]

_ON, _OFF = ("on", "true", "yes"), ("off", "false", "no")


class OptionTypeError(ValueError):
    """An option's value has the wrong type (e.g. text for a number); the message names the option."""


def checked_option(name: str, kind: Any, value: Any) -> Any:
    """``value`` as the type of option ``name``, or an :class:`OptionTypeError` naming both."""
    if value is None and type(None) in get_args(kind):
        return None
    if type(None) in get_args(kind):  # Optional[X]
        kind = next(k for k in get_args(kind) if k is not type(None))
    got = f"got {value!r} ({type(value).__name__})"
    if kind is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in _ON + _OFF:
            return value.lower() in _ON
        raise OptionTypeError(f"option {name}: expected on or off, {got}.")
    if get_origin(kind) is Literal:
        if isinstance(value, str) and value in get_args(kind):
            return value
        raise OptionTypeError(f"option {name}: expected one of {', '.join(get_args(kind))}, {got}.")
    if kind is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        raise OptionTypeError(f"option {name}: expected a whole number, {got}.")
    if kind is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        if isinstance(value, str):  # PyYAML reads 1e-4 (no dot) as text
            try:
                return float(value)
            except ValueError:
                pass
        raise OptionTypeError(f"option {name}: expected a number, {got}.")
    if kind is str:
        if isinstance(value, (str, os.PathLike)):
            return os.fspath(value)
        raise OptionTypeError(f"option {name}: expected text, {got}; in YAML, quote it.")
    if get_origin(kind) is list:
        item = get_args(kind)[0]
        if isinstance(value, (list, tuple)):
            return [checked_option(f"{name}[{i}]", item, v) for i, v in enumerate(value)]
        raise OptionTypeError(f"option {name}: expected a list, {got}.")
    raise TypeError(f"option {name}: no check for type {kind}")


class _OptionLoader(yaml.SafeLoader):
    """YAML 1.2 booleans: only true / false. PyYAML's YAML 1.1 rules also make on / off / yes / no
    booleans, which would turn ``split: off`` or ``output_dir: yes`` into ``False`` / ``True``; here they
    stay text (boolean options accept on / off / yes / no as text)."""


_OptionLoader.yaml_implicit_resolvers = {
    first: [(tag, regexp) for tag, regexp in resolvers if tag != "tag:yaml.org,2002:bool"]
    for first, resolvers in yaml.SafeLoader.yaml_implicit_resolvers.items()
}
_OptionLoader.add_implicit_resolver(
    "tag:yaml.org,2002:bool", re.compile(r"^(?:true|True|TRUE|false|False|FALSE)$"), list("tTfF")
)


def read_options(path: Path | str) -> dict[str, Any]:
    """The ``option: value`` mapping of a YAML config file; invalid YAML names the file, line and column."""
    path = Path(path)
    try:
        values = yaml.load(path.read_text(), Loader=_OptionLoader)
    except yaml.MarkedYAMLError as error:
        mark = error.problem_mark or error.context_mark
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        raise ValueError(f"{path} is not valid YAML{where}: {error.problem or error.context}.") from None
    except yaml.YAMLError as error:
        raise ValueError(f"{path} is not valid YAML: {error}.") from None
    values = values or {}
    if not isinstance(values, dict):
        raise ValueError(f"{path}: a training config must be a YAML mapping of option: value.")
    return values
