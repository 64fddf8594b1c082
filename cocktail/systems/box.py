"""Boxes of states: :class:`Interval` (a plant's X and X0, ``plant.safe`` and ``plant.init``) and the two operations
every module needs on a box, clipping into it and sampling from it.

An unbounded dimension of X (``-inf``/``inf``) stays unbounded here: it has no centre (0 is used) and its
half-width is infinite, so the normalised distance to the centre, ``(x - centre) / scale``, vanishes there
(``scale`` is 1 where ``half`` is infinite, and the :attr:`Interval.bounded` mask drops the term).

These are the float32 boxes simulation and training use; the verifiers take X and X0 in float64 from the config's
decimals (:func:`cocktail.verify.sets.exact_bounds`), not from these, which rounding to float32 would move.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import torch


def clip_box(x: torch.Tensor, low: torch.Tensor, high: torch.Tensor) -> torch.Tensor:
    """``x`` clipped to the box ``[low, high]`` elementwise: the one clip to U every module uses."""
    return torch.maximum(torch.minimum(x, high), low)


def sample_box(low: torch.Tensor, high: torch.Tensor, n: int, generator: torch.Generator) -> torch.Tensor:
    """``n`` points uniform in the box ``[low, high]``, shape ``[n, dim]``."""
    u = torch.rand((n, low.numel()), generator=generator, dtype=low.dtype)
    return low + (high - low) * u


@dataclass(frozen=True, eq=False)
class Interval:
    """The box ``[low, high]`` of states, with what the trainers, attacks and verifiers derive from it once.

    Example:
        >>> box = Interval(torch.tensor([-1.0, -float("inf")]), torch.tensor([3.0, float("inf")]))
        >>> box.centre, box.half, box.bounded
        (tensor([1., 0.]), tensor([2., inf]), tensor([ True, False]))
        >>> box.scale
        tensor([2., 1.])
        >>> box.contains(torch.tensor([[0.0, 5.0], [4.0, 0.0]]))
        tensor([[ True],
                [False]])
    """

    low: torch.Tensor
    high: torch.Tensor

    @cached_property
    def half(self) -> torch.Tensor:
        """The half-width, ``inf`` in an unbounded dimension."""
        return (self.high - self.low) / 2

    @cached_property
    def bounded(self) -> torch.Tensor:
        """Which dimensions are bounded."""
        return self.half.isfinite()

    @cached_property
    def centre(self) -> torch.Tensor:
        """The midpoint, 0 in an unbounded dimension."""
        return torch.where(self.bounded, (self.high + self.low) / 2, 0.0)

    @cached_property
    def scale(self) -> torch.Tensor:
        """The half-width where bounded, 1 elsewhere: what distances to the centre are measured in."""
        return torch.where(self.bounded, self.half, 1.0)

    def contains(self, x: torch.Tensor) -> torch.Tensor:
        """Whether each point of ``x`` (``[..., dim]``) is in the box, shape ``[..., 1]``."""
        low, high = self.low.to(x.dtype), self.high.to(x.dtype)
        return ((x >= low) & (x <= high)).all(-1, keepdim=True)

    def sample(self, n: int, generator: torch.Generator) -> torch.Tensor:
        """``n`` points uniform in the box (bounded dimensions only make sense), shape ``[n, dim]``."""
        return sample_box(self.low, self.high, n, generator)

    def clip(self, x: torch.Tensor) -> torch.Tensor:
        return clip_box(x, self.low, self.high)
