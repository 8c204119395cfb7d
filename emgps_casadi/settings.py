"""What every settings class shares: copies with a few fields changed, and plain data for JSON and TOML.

Each stage keeps its settings in one frozen dataclass that validates itself in ``__post_init__``
(:class:`~emgps_casadi.em.EMSettings`, :class:`~emgps_casadi.dynamics.DynamicsSettings`, …). They
inherit :class:`Settings`, so an unknown name, a renamed one or a missing one is refused the same
way everywhere, with one message naming it.
"""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar, Mapping

from .errors import UsageError


class Settings:
    """Mixin for a frozen settings dataclass: :meth:`replace`, :meth:`to_dict`, :meth:`from_dict`."""

    KIND: ClassVar[str] = "setting"
    """What an unknown name is said not to be (``"EM setting"``)."""

    RENAMED: ClassVar[Mapping[str, str]] = {}
    """Old names of fields, each with the field's name now, refused with a message that says so."""

    @classmethod
    def check_names(cls, names) -> None:
        """Refuse any of ``names`` that is not a field, naming it (and its new name if it was renamed)."""
        known = {f.name for f in dataclasses.fields(cls)}
        for name in sorted(set(names) - known):
            if name in cls.RENAMED:
                raise UsageError(f"{name}: renamed to {cls.RENAMED[name]} ({cls.KIND})")
            raise UsageError(f"{name}: unknown {cls.KIND} (known: {', '.join(sorted(known))})")

    def replace(self, **changes):
        """Return a validated copy with some fields replaced."""
        self.check_names(changes)
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        """Return the settings as plain data (nested settings as dicts, tuples as lists)."""
        return {f.name: _plain(getattr(self, f.name)) for f in dataclasses.fields(self)}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]):
        """Return validated settings from plain data (:meth:`to_dict`'s output, or a task file's table)."""
        data = dict(data)
        cls.check_names(data)
        for f in dataclasses.fields(cls):
            if f.name not in data:
                if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                    raise UsageError(f"{f.name}: missing ({cls.KIND} without a default)")
                continue
            value = data[f.name]
            nested = _settings_class(cls, f)
            if nested is not None and isinstance(value, Mapping):
                data[f.name] = nested.from_dict(value)
            elif isinstance(value, list):
                data[f.name] = _tuples(value)
        return cls(**data)


def _plain(value):
    if isinstance(value, Settings):
        return value.to_dict()
    if isinstance(value, (tuple, list)):
        return [_plain(v) for v in value]
    return value


def _tuples(value):
    return tuple(_tuples(v) for v in value) if isinstance(value, list) else value


def _settings_class(cls, field: dataclasses.Field):
    """The settings class of a nested field (``GPSSettings.policy``), from its metadata's
    ``"settings"`` (a field whose default is ``None``) or its default."""
    if "settings" in field.metadata:
        return field.metadata["settings"]
    if field.default_factory is not dataclasses.MISSING:
        default = field.default_factory()
    elif field.default is not dataclasses.MISSING:
        default = field.default
    else:
        return None
    return type(default) if isinstance(default, Settings) else None
