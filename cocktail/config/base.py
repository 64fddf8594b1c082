"""What every schema file shares: the error a config value raises, the box, and the checks that name a key."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

from omegaconf import MISSING, DictConfig, OmegaConf


class ConfigError(ValueError):
    """A configuration value that is well-typed but impossible."""


@dataclass
class Box:
    """An axis-aligned box ``{x : low <= x <= high}``; ``.inf`` leaves a side open."""

    low: list[float] = MISSING
    high: list[float] = MISSING


@dataclass
class HalfSpace:
    """``{x : a . x <= b}``: a linear constraint on the state (a safe distance that grows with speed, say)."""

    a: list[float] = MISSING
    b: float = MISSING



def require(ok: bool, key: str, message: str) -> None:
    """Raise :class:`ConfigError` ``"key: message"`` unless ``ok``."""
    if not ok:
        raise ConfigError(f"{key}: {message}")


def require_box(box: Box, key: str, dim: int, flat: bool = False) -> None:
    """A box of ``dim`` values per side, no NaN, low < high in every dimension (low <= high with ``flat``: an
    initial set may fix a state, as ACC's does its cars' internal states)."""
    require(len(box.low) == dim, f"{key}.low", f"expected {dim} values, got {len(box.low)}")
    require(len(box.high) == dim, f"{key}.high", f"expected {dim} values, got {len(box.high)}")
    for i, (lo, hi) in enumerate(zip(box.low, box.high, strict=True)):
        require(not (math.isnan(lo) or math.isnan(hi)), key, f"dimension {i} is NaN")
        require(lo < hi or (flat and lo == hi), key, f"empty in dimension {i}: low={lo} {'>' if flat else '>='} high={hi}")


def unknown_keys(node: DictConfig, prefix: str = "") -> list[str]:
    """Keys under ``node`` that its schema (the dataclass of each structured node) does not declare: what
    ``+system.taux=1`` or ``+distill.pp=3`` adds. Values of free-form dicts (``system.params``, ``expert``) are
    checked against their own element schema where they have one."""
    out = []
    schema = OmegaConf.get_type(node)
    declared = {f.name for f in dataclasses.fields(schema)} if dataclasses.is_dataclass(schema) else None
    for key in node.keys():
        if declared is not None and key not in declared:
            out.append(f"{prefix}{key}")
        elif isinstance(node[key], DictConfig):  # a section (a None-valued optional one has no keys)
            out += unknown_keys(node[key], f"{prefix}{key}.")
    return out


def refuse_unknown_keys(cfg: DictConfig) -> None:
    """Refuse the first key the schema does not declare, naming it."""
    unknown = unknown_keys(cfg)
    require(not unknown, unknown[0] if unknown else "", "not a setting (a typo?); Hydra's '+key=value' adds keys the "
            "schema does not have, and nothing would read this one")
