"""Registries: one table per choice (attacks, losses, verifiers, methods), name -> entry point and label.

Each concept module owns its table (``cocktail.attacks.ATTACKS``, ``cocktail.distill.LOSSES``, ...) and registers
its choices next to their code, in the style of safe-control-gym's ``register``. Config validation, the report and
the docs read the same table, so adding a choice touches one file.

Example:
    >>> from cocktail.registry import Registry
    >>> COLOURS = Registry("colour")
    >>> @COLOURS.register("red", label="Red")
    ... def red():
    ...     return "#f00"
    >>> COLOURS["red"].entry()
    '#f00'
    >>> COLOURS.names()
    ['red']
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, Iterator


@dataclass(frozen=True)
class Entry:
    name: str
    entry: Any  # the class or function that implements the choice
    label: str  # how reports print it
    doc: str = ""  # one line for the docs and error messages
    extra: dict = field(default_factory=dict)  # anything else the owner needs (defaults, artefact paths, ...)


_DECORATOR = object()


class Registry:
    """An ordered name -> :class:`Entry` table whose lookups fail with the list of known names."""

    def __init__(self, what: str):
        self.what = what
        self._entries: dict[str, Entry] = {}

    def register(self, name: str, entry: Any = _DECORATOR, *, label: str | None = None, doc: str = "", **extra):
        """Register ``entry`` under ``name``; without ``entry``, a decorator."""
        def add(obj: Any) -> Any:
            if name in self._entries:
                raise KeyError(f"{self.what} {name!r} is registered twice")
            text = doc or (getattr(obj, "__doc__", None) or "").strip().split("\n")[0]
            self._entries[name] = Entry(name, obj, label or name, text, dict(extra))
            return obj

        return add if entry is _DECORATOR else add(entry)

    def __getitem__(self, name: str) -> Entry:
        try:
            return self._entries[name]
        except KeyError:
            raise KeyError(f"unknown {self.what} {name!r}: expected one of {self.names()}") from None

    def __contains__(self, name: object) -> bool:
        return name in self._entries

    def __iter__(self) -> Iterator[str]:
        return iter(self._entries)

    def __len__(self) -> int:
        return len(self._entries)

    def names(self) -> list[str]:
        return list(self._entries)

    def label(self, name: str) -> str:
        return self._entries[name].label if name in self._entries else name

    def check(self, name: str, key: str, error: Callable[[str], Exception] = ValueError) -> None:
        """Raise ``error`` naming the config ``key`` if ``name`` is not registered."""
        if name not in self._entries:
            raise error(f"{key}: unknown {self.what} {name!r}, expected one of {self.names()}")
