"""A settings field's own docstring and default, for help texts that cannot drift from the code.

A settings dataclass documents each field with the string literal under it; Python keeps no such
attribute docstring at run time, so it is read from the class's source. The command line builds
its help from here (``emgps em --help``), so a default lives in one place: its settings class.
"""

from __future__ import annotations

import ast
import dataclasses
import functools
import inspect
import re
import textwrap


@functools.lru_cache(maxsize=None)
def field_docs(cls) -> dict[str, str]:
    """Return ``{field name: its docstring}`` of a dataclass (fields without one are left out)."""
    tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    body = tree.body[0].body
    out = {}
    for node, after in zip(body, body[1:]):
        if isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name) and isinstance(after, ast.Expr) \
                and isinstance(after.value, ast.Constant) and isinstance(after.value.value, str):
            out[node.target.id] = inspect.cleandoc(after.value.value)
    return out


def _plain(text: str) -> str:
    # reStructuredText roles and literals as plain text
    text = re.sub(r":\w+:`~?([^`]+)`", lambda m: m.group(1).split(".")[-1], text)
    return " ".join(text.replace("``", "").split())


def first_sentence(text: str) -> str:
    """The first sentence of ``text`` (up to the first full stop followed by a space), as plain text."""
    plain = _plain(text)
    match = re.search(r"(?<!e\.g)(?<!i\.e)\.\s", plain + " ")
    return plain if match is None else plain[: match.start()]


def field_default(cls, name: str):
    """The default of dataclass field ``name`` (``dataclasses.MISSING`` when it has none)."""
    field = next(f for f in dataclasses.fields(cls) if f.name == name)
    if field.default is not dataclasses.MISSING:
        return field.default
    if field.default_factory is not dataclasses.MISSING:
        return field.default_factory()
    return dataclasses.MISSING


def field_help(cls, name: str, default: str | None = None) -> str:
    """A help text for the setting ``cls.name``: its docstring's first sentence and its default.

    ``default`` replaces the printed default (e.g. "the task file's"); a field whose default is
    ``None`` and no ``default`` given prints none.
    """
    doc = first_sentence(field_docs(cls).get(name, name.replace("_", " ")))
    value = field_default(cls, name) if default is None else default
    if value is None or value is dataclasses.MISSING:
        return doc
    return f"{doc} (default: {value})"
