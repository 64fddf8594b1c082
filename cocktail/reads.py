"""Which settings a piece of code read: :class:`ReadLog` records every value read from one config while it is open.

The scheduler opens one around each stage and keeps what it read in the stage's marker, so which settings a later
run may change is derived from the code that ran, not from a table kept by hand: a new setting, or a stage that
starts reading another section's, is covered the day it is read. A setting's record is its resolved value; a
section's (a ``DictConfig`` read as a whole: iterated, or handed on) is its list of keys, so adding an expert to
``expert`` changes what the stages that read the expert list read; a list is a value.

Reads are seen where OmegaConf fetches a child node (``DictConfig._get_node``, through which attribute and item
access, ``get``, iteration and ``OmegaConf.to_container`` all go; omegaconf is pinned). Copies made by
``copy.deepcopy`` or ``OmegaConf.merge`` keep their parent, so what is read from them is recorded under the same
keys.

Example:
    >>> from omegaconf import OmegaConf
    >>> cfg = OmegaConf.create({"mix": {"lr": 0.1, "epochs": 4}, "seed": 0, "tag": "${seed}"})
    >>> with ReadLog(cfg) as log:
    ...     _ = cfg.mix.lr + cfg.seed
    ...     _ = cfg.tag
    >>> log.values
    {'mix': {'__keys__': ['lr', 'epochs']}, 'mix.lr': 0.1, 'seed': 0, 'tag': 0}
    >>> changed(log.values, OmegaConf.merge(cfg, {"mix": {"lr": 0.2}}))
    ['mix.lr']
"""

from __future__ import annotations

import json
from enum import Enum
from typing import Any

from omegaconf import DictConfig, ListConfig, OmegaConf

from cocktail.io import json_safe

KEYS = "__keys__"  # a section's record: {KEYS: its keys, in order}
_ABSENT = object()
_open: list[ReadLog] = []  # the logs being written, innermost last
_get_node = DictConfig._get_node  # OmegaConf's own, wrapped while a log is open


class ReadLog:
    """Record, while open, every setting read from ``cfg`` (or from a copy of one of its sections): ``values`` maps
    each dotted key to what it was when first read, as :func:`record` gives it."""

    def __init__(self, cfg: DictConfig):
        self.root, self.values, self._busy = cfg, {}, False
        # (parent, key) pairs already seen, each with its parent kept alive so that its id is not reused: a stage
        # that reads one setting in a loop pays for naming it once
        self._seen: dict[tuple[int, object], DictConfig] = {}

    def __enter__(self) -> ReadLog:
        _open.append(self)
        DictConfig._get_node = _recording_get_node
        return self

    def __exit__(self, *exc) -> None:
        _open.remove(self)
        if not _open:
            DictConfig._get_node = _get_node

    def _note(self, parent: DictConfig, key, node) -> None:
        if self._busy or self._seen.get((id(parent), key)) is parent:  # what recording reads itself; a repeat
            return
        self._seen[(id(parent), key)] = parent
        self._busy = True
        try:
            if parent._get_root() is self.root:
                full = parent._get_full_key(key)
                if full not in self.values:
                    self.values[full] = record(node)
        finally:
            self._busy = False


def _recording_get_node(self, key, *args, **kwargs):
    node = _get_node(self, key, *args, **kwargs)
    if node is not None:
        for log in _open:
            log._note(self, key, node)
    return node


def record(node: Any) -> Any:
    """What a read of ``node`` (a config node or a plain value) records: JSON-comparable, interpolations resolved."""
    if isinstance(node, DictConfig):
        return None if node._is_none() else {KEYS: [str(k) for k in node.keys()]}
    if isinstance(node, ListConfig):
        value = None if node._is_none() else OmegaConf.to_container(node, resolve=True, enum_to_str=True)
    elif hasattr(node, "_dereference_node"):  # a value node
        value = node._dereference_node()._value()
    else:
        value = node
    value = value.name if isinstance(value, Enum) else value
    return json.loads(json.dumps(json_safe(value)))  # as a marker holds it, once written and read back


def current(cfg: DictConfig, key: str) -> Any:
    """The record that reading ``key`` from ``cfg`` would give now, or ``_ABSENT`` where ``cfg`` has no such key."""
    node = OmegaConf.select(cfg, key, default=_ABSENT, throw_on_missing=False)
    return node if node is _ABSENT else record(node)


def changed(values: dict, cfg: DictConfig) -> list[str]:
    """The keys of a record (``ReadLog.values``) whose value in ``cfg`` differs from the one recorded."""
    return [k for k, v in values.items() if current(cfg, k) != v]


def shown(value: Any) -> str:
    """A recorded value for a message (a section as its keys, a key that is gone as such)."""
    if value is _ABSENT:
        return "absent"
    return repr(value[KEYS]) if isinstance(value, dict) and KEYS in value else repr(value)
