"""Immutable configuration sections: the base shared by every configuration tree of pcreg.

A *section* is a frozen dataclass whose fields are options (plain values) or other sections. It follows
scikit-learn's parameter protocol, so a Registrator that holds a tree (``MTPCRRegistrator(config=...)``)
supports nested ``set_params(config__coarse__num_seeds=32)`` and ``sklearn.base.clone``:

- :meth:`ConfigSection.get_params` lists the fields, nested ones as ``section__field``;
- :meth:`ConfigSection.replace` (and its alias :meth:`ConfigSection.set_params`) returns a **new**, validated
  tree with some fields changed; sections never change in place;
- :meth:`ConfigSection.to_dict` / :meth:`ConfigSection.from_dict` give and read JSON-ready dicts; unknown keys
  are an error that names them.

This module imports nothing heavy; the sections themselves live beside the code that uses them
(:mod:`pcreg.models.config`, :mod:`pcreg.training.recipe`).
"""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar, TypeVar

__all__ = ["ConfigSection"]

S = TypeVar("S", bound="ConfigSection")


class ConfigSection:
    """Mixin of the frozen dataclass sections of a configuration tree (see the module docstring).

    Subclasses are ``@dataclass(frozen=True)``; they may set :attr:`SECTIONS` (field name -> section class)
    for fields that hold sections, so that dicts given there are turned into sections, and implement
    :meth:`validate` (called after construction and after every :meth:`replace`).

    Examples:
        >>> from dataclasses import dataclass
        >>> @dataclass(frozen=True)
        ... class Inner(ConfigSection):
        ...     k: int = 3
        >>> @dataclass(frozen=True)
        ... class Outer(ConfigSection):
        ...     SECTIONS = {"inner": Inner}
        ...     inner: Inner = Inner()
        ...     name: str = "a"
        >>> Outer().replace(inner__k=5).inner.k
        5
        >>> Outer.from_dict({"inner": {"k": 7}}).to_dict()
        {'inner': {'k': 7}, 'name': 'a'}
    """

    SECTIONS: ClassVar[dict[str, type]] = {}
    _registry: ClassVar[dict[str, type]] = {}

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        ConfigSection._registry[f"{cls.__module__}.{cls.__qualname__}"] = cls

    @classmethod
    def registered(cls, name: str) -> type | None:
        """The section class of the qualified ``name`` (importing it on demand from pcreg's own modules only)."""
        if name not in ConfigSection._registry and name.startswith("pcreg."):
            import importlib

            try:
                importlib.import_module(name.rsplit(".", 1)[0])
            except ImportError:
                return None
        return ConfigSection._registry.get(name)

    def __post_init__(self) -> None:
        for name, kind in self.SECTIONS.items():
            value = getattr(self, name)
            if isinstance(value, dict):
                object.__setattr__(self, name, kind.from_dict(value))
            elif not isinstance(value, kind):
                raise TypeError(f"{type(self).__name__}.{name} must be a {kind.__name__} or a dict of its fields, "
                                f"got {type(value).__name__}")
        for f in dataclasses.fields(self):  # lists (from JSON) become tuples, so trees stay hashable
            if isinstance(getattr(self, f.name), list):
                object.__setattr__(self, f.name, tuple(getattr(self, f.name)))
        self.validate()

    def validate(self) -> None:
        """Raise ValueError / TypeError naming the first bad field (subclasses override)."""

    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        """The names of the fields, in declaration order."""
        return tuple(f.name for f in dataclasses.fields(cls))

    # -- scikit-learn parameter protocol ----------------------------------------------------------------

    def get_params(self, deep: bool = True) -> dict[str, Any]:
        """The fields; with ``deep``, the fields of nested sections too, as ``section__field``."""
        out: dict[str, Any] = {}
        for name in self.field_names():
            value = getattr(self, name)
            if deep and isinstance(value, ConfigSection):
                out.update((f"{name}__{k}", v) for k, v in value.get_params(deep=True).items())
            out[name] = value
        return out

    def set_params(self: S, **params: Any) -> S:
        """The same as :meth:`replace`: a new section (sections are immutable)."""
        return self.replace(**params)

    def __sklearn_clone__(self: S) -> S:
        return self  # immutable: a clone may share it

    def replace(self: S, **changes: Any) -> S:
        """A validated copy with some fields changed; nested fields as ``section__field``.

        Raises:
            ValueError: an unknown field, listing the valid ones.
        """
        names = self.field_names()
        direct: dict[str, Any] = {}
        nested: dict[str, dict[str, Any]] = {}
        for key, value in changes.items():
            head, sep, rest = key.partition("__")
            if head not in names:
                raise ValueError(f"unknown {type(self).__name__} field {head!r}; valid fields are: {', '.join(names)}")
            if sep:
                nested.setdefault(head, {})[rest] = value
            else:
                direct[head] = value
        for head, sub in nested.items():
            base = direct.get(head, getattr(self, head))
            if isinstance(base, dict) and head in self.SECTIONS:
                base = self.SECTIONS[head].from_dict(base)
            if not isinstance(base, ConfigSection):
                raise ValueError(f"{type(self).__name__}.{head} is not a section; set it directly, not {head}__...")
            direct[head] = base.replace(**sub)
        return dataclasses.replace(self, **direct) if direct else self

    # -- dicts ------------------------------------------------------------------------------------------

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict (tuples become lists, sections dicts); :meth:`from_dict` inverts it."""
        return {name: _plain(getattr(self, name)) for name in self.field_names()}

    @classmethod
    def from_dict(cls: type[S], d: dict[str, Any]) -> S:
        """Build a section from :meth:`to_dict` output (missing fields take their defaults).

        Raises:
            ValueError: keys that are not fields, named.
            TypeError: ``d`` is not a dict.
        """
        if not isinstance(d, dict):
            raise TypeError(f"{cls.__name__}.from_dict needs a dict of fields, got {type(d).__name__}")
        unknown = sorted(set(d) - set(cls.field_names()))
        if unknown:
            raise ValueError(f"unknown {cls.__name__} field(s) {unknown}; valid fields are: "
                             f"{', '.join(cls.field_names())}")
        return cls(**d)


def _plain(value: Any) -> Any:
    if isinstance(value, ConfigSection):
        return value.to_dict()
    if isinstance(value, (tuple, list)):
        return [_plain(v) for v in value]
    return value
