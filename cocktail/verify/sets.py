"""The property a verifier proves, in float64: X (a box and half-spaces, less avoid boxes), X0, U, and a reach target.

The config's numbers are used exactly (:func:`exact_bounds`), never the plant's float32 buffers; every verifier and
the falsifier ask :func:`inside_X` (a set) and :func:`in_X` (states) the same question.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass

import torch

from cocktail.affine import Affine
from cocktail.systems import PlantModel

_READ: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()  # plant -> its bounds, read from its config once


def exact_bounds(plant: PlantModel) -> dict[str, tuple[torch.Tensor, torch.Tensor]]:
    """X0 (``init``), X (``safe``, its box; ``halfspaces``: A [m, n], b [m] with A x <= b; ``avoid``: the boxes it
    leaves out, low and high [k, n]) and U (``control``) as the config states them, in float64: the plant's float32
    buffers round 0.8 up to 0.8000000119 and 0.209 up to 0.2090000063, which would enlarge X and shrink X0. Read
    from the config once per plant (reading it at every step of a proof was a sixth of its time); each call gets its
    own copies."""
    if plant not in _READ:
        _READ[plant] = _read_bounds(plant)
    return {k: tuple(t.clone() for t in v) for k, v in _READ[plant].items()}


def _read_bounds(plant: PlantModel) -> dict[str, tuple[torch.Tensor, torch.Tensor]]:
    cfg = plant.cfg
    as64 = lambda box: (torch.tensor(list(box.low), dtype=torch.float64),  # noqa: E731
                        torch.tensor(list(box.high), dtype=torch.float64))
    halfspaces = list(cfg.get("halfspaces", None) or [])
    A = torch.tensor([list(h.a) for h in halfspaces], dtype=torch.float64).reshape(-1, plant.state_dim)
    b = torch.tensor([h.b for h in halfspaces], dtype=torch.float64)
    avoid = [as64(box) for box in (cfg.get("avoid", None) or [])]
    avoid = (torch.stack([a[0] for a in avoid]), torch.stack([a[1] for a in avoid])) if avoid else \
        (torch.zeros(0, plant.state_dim, dtype=torch.float64),) * 2
    return {"init": as64(cfg.init), "safe": as64(cfg.safe), "control": as64(cfg.control), "halfspaces": (A, b),
            "avoid": avoid}


def inside_X(plant: PlantModel, lo: torch.Tensor, hi: torch.Tensor, Z: Affine | None = None) -> torch.Tensor:
    """[K]: whether each set lies in X: its box [lo, hi] in X's box, the set (the zonotope ``Z`` if given, else
    the box) in every half-space, by its support function ``max a . x = a . c + |a G|_1 + |a| . r`` (exact on Z),
    and its box apart from every avoid box (beside it in some dimension)."""
    bounds = exact_bounds(plant)
    (safe_lo, safe_hi), (A, b), (a_lo, a_hi) = bounds["safe"], bounds["halfspaces"], bounds["avoid"]
    inside = ((lo >= safe_lo) & (hi <= safe_hi) & lo.isfinite() & hi.isfinite()).all(-1)  # never an unbounded set
    if len(b):
        Z = Affine.from_box(lo, hi) if Z is None else Z
        support = (Z.c @ A.T + (A @ Z.G).abs().sum(-1) + Z.r @ A.abs().T)
        inside &= (support <= b).all(-1)
    if len(a_lo):
        apart = ((hi.unsqueeze(-2) < a_lo) | (lo.unsqueeze(-2) > a_hi)).any(-1)  # [K, k]
        inside &= apart.all(-1)
    return inside


def in_X(plant: PlantModel, states: torch.Tensor) -> torch.Tensor:
    """[...]: whether each state ([..., n]) lies in X (box and half-spaces, outside the avoid boxes), in float64
    (:func:`exact_bounds`)."""
    bounds = exact_bounds(plant)
    (safe_lo, safe_hi), (A, b), (a_lo, a_hi) = bounds["safe"], bounds["halfspaces"], bounds["avoid"]
    x = states.double()
    inside = ((x >= safe_lo) & (x <= safe_hi)).all(-1) & (x @ A.T <= b).all(-1)
    if len(a_lo):
        s = x.unsqueeze(-2)
        inside &= ~((s >= a_lo) & (s <= a_hi)).all(-1).any(-1)
    return inside


@dataclass
class Target:
    """The reach part of a reach-avoid property: be inside [lo, hi] at the last step (``when="final"``), at some
    step (``"any"``) or at every step (``"always"``) from step ``first`` on; the avoid part is leaving X (whose
    avoid boxes are obstacles)."""

    lo: torch.Tensor
    hi: torch.Tensor
    when: str = "final"
    first: int = 1

    def _required(self, inside: torch.Tensor) -> torch.Tensor:
        """``inside`` [T + 1, ...] per step -> whether the property holds, as ``when`` asks."""
        if self.when == "final":
            return inside[-1]
        window = inside[self.first:]
        return window.any(0) if self.when == "any" else window.all(0)

    def proved(self, boxes: list[tuple[torch.Tensor, torch.Tensor]]) -> torch.Tensor:
        """[K]: whether each initial box's reachable boxes (per step, [K, n]) are inside the target as required."""
        lo, hi = torch.stack([b[0] for b in boxes]), torch.stack([b[1] for b in boxes])  # [T + 1, K, n]
        return self._required(((lo >= self.lo) & (hi <= self.hi)).all(-1))

    def met(self, paths: torch.Tensor) -> torch.Tensor:
        """[N]: whether each simulated path ([N, T + 1, n]) meets the target as required."""
        return self._required(((paths >= self.lo) & (paths <= self.hi)).all(-1).T)
