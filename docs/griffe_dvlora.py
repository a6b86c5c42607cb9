"""Griffe extension for the API pages: the project's two ways of documenting a value become docstrings.

- ``#:`` comment lines right above a module or class attribute (the Sphinx convention used throughout
  dvlora and endodac_recipe), which griffe itself does not read;
- Sphinx roles such as ``:class:`X` `` render as code;
- ``field(..., metadata={"help": "..."})`` on dataclass fields (``DVLoraConfig``, ``TrainConfig``): the help
  text becomes the field's docstring, and the class gets a Parameters section listing every field with
  its type, default and help, so a config's arguments are documented where its signature is.

Loaded by mkdocs.yml (``extensions: [docs/griffe_dvlora.py]``); the code itself is not changed.
"""

from __future__ import annotations

import ast
import re
from typing import Any

import griffe

# Sphinx cross-reference roles (":class:`X`") in the docstrings: Markdown shows them as code.
_ROLE = re.compile(r":(?:class|func|meth|attr|data|mod|exc|obj):`~?([^`]+)`")


# Only the project's own objects: PEFT is loaded too (for inherited signatures) and documents itself.
_PACKAGES = ("dvlora", "endodac_recipe")


def _ours(obj: griffe.Object) -> bool:
    return obj.path.split(".")[0] in _PACKAGES


def _markdown(text: str) -> str:
    return _ROLE.sub(r"`\1`", text)


_CODE_SPAN = re.compile(r"(`+[^`]*`+)")


def _plain(text: str) -> str:
    """Help strings and comments are plain text: ``runs/endodac-<time>`` is not an HTML tag.

    ``<`` is escaped outside code spans only (inside them Markdown shows text as it is).
    """
    parts = _CODE_SPAN.split(_markdown(text))
    return "".join(part if i % 2 else part.replace("<", "&lt;") for i, part in enumerate(parts))


def _help_of_field(value: ast.AST | None) -> str | None:
    """The ``help`` string of ``field(..., metadata={"help": ...})``, or None."""
    if not (isinstance(value, ast.Call) and getattr(value.func, "id", getattr(value.func, "attr", None)) == "field"):
        return None
    for keyword in value.keywords:
        if keyword.arg == "metadata" and isinstance(keyword.value, ast.Dict):
            for key, item in zip(keyword.value.keys, keyword.value.values):
                if isinstance(key, ast.Constant) and key.value == "help" and isinstance(item, ast.Constant):
                    return str(item.value)
    return None


def _comment_above(attr: griffe.Attribute) -> str | None:
    """The ``#:`` comment block directly above the attribute's first line, or None."""
    if attr.lineno is None or attr.filepath is None or isinstance(attr.filepath, list):
        return None
    lines = attr.filepath.read_text(encoding="utf-8").splitlines()
    comment: list[str] = []
    index = attr.lineno - 2
    while index >= 0 and lines[index].strip().startswith("#:"):
        comment.insert(0, lines[index].strip()[2:].strip())
        index -= 1
    return " ".join(comment) or None


class ProjectDocstrings(griffe.Extension):
    """Docstrings from ``#:`` comments and dataclass ``help`` metadata (see the module docstring)."""

    def on_instance(self, *, node: Any, obj: griffe.Object, agent: Any, **kwargs: Any) -> None:
        if obj.docstring is not None and _ours(obj):
            obj.docstring.value = _markdown(obj.docstring.value)

    def on_attribute_instance(self, *, node: Any, attr: griffe.Attribute, agent: Any, **kwargs: Any) -> None:
        if attr.docstring is not None or not _ours(attr):
            return
        text = None
        if isinstance(node, (ast.AnnAssign, ast.Assign)):
            text = _help_of_field(node.value)
        text = text or _comment_above(attr)
        if text:
            attr.docstring = griffe.Docstring(_plain(text), parent=attr, lineno=attr.lineno)

    def on_class_members(self, *, node: Any, cls: griffe.Class, agent: Any, **kwargs: Any) -> None:
        if not isinstance(node, ast.ClassDef) or not _ours(cls):
            return
        fields = [
            (statement.target.id, statement)
            for statement in node.body
            if isinstance(statement, ast.AnnAssign)
            and isinstance(statement.target, ast.Name)
            and _help_of_field(statement.value) is not None
        ]
        if not fields or cls.docstring is None:
            return
        parameters = []
        for name, statement in fields:
            member = cls.members.get(name)
            parameters.append(
                griffe.DocstringParameter(
                    name,
                    annotation=member.annotation if member is not None else None,
                    description=_plain(_help_of_field(statement.value) or ""),
                    value=_default_of_field(statement.value),
                )
            )
        # Parsed once here so that the Parameters section follows the class's own text.
        sections = cls.docstring.parse(cls.docstring.parser or "google")
        sections.append(griffe.DocstringSectionParameters(parameters, title="Fields (constructor arguments)"))
        cls.docstring.parsed = sections


def _default_of_field(value: ast.AST | None) -> str | None:
    """The source of the ``default=`` (or ``default_factory=``) of a ``field(...)`` call."""
    if isinstance(value, ast.Call):
        for keyword in value.keywords:
            if keyword.arg == "default":
                return ast.unparse(keyword.value)
            if keyword.arg == "default_factory":
                return f"{ast.unparse(keyword.value)}()"
    return None
