"""Lazy package exports (PEP 562): a package's public names imported from their modules when first used.

``import endodac_recipe.data`` then imports no torch, so the commands' ``--help`` and argument errors answer
without it (``tests/test_command_imports.py``). The standard library has no helper for this.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from typing import Any


def lazy_exports(
    package: str, exports: dict[str, str], namespace: dict[str, Any]
) -> tuple[Callable[[str], Any], Callable[[], list[str]]]:
    """A package's ``__getattr__`` and ``__dir__`` for ``exports`` (public name -> module within ``package``).

    Args:
        package: the package's ``__name__``.
        exports: where each lazily exported name lives, e.g. ``{"SyntheticScene": "scene"}``.
        namespace: the package's ``globals()``; a name is stored there once imported.
    """

    def __getattr__(name: str) -> Any:
        module = exports.get(name)
        if module is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(importlib.import_module(f".{module}", package), name)
        namespace[name] = value
        return value

    def __dir__() -> list[str]:
        return sorted(set(namespace) | set(exports))

    return __getattr__, __dir__
