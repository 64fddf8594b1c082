"""Lipschitz constants of a network: the paper's product of spectral norms, a tighter certified local bound over a
box, and a sampled lower bound, so the gap between them is visible."""

from __future__ import annotations

import torch
from torch import nn

from cocktail.evaluation import sampled_lipschitz_lower_bound
from cocktail.nets import spectral_product
from cocktail.verify.bounds import hidden_bounds


def _derivative_range(layer: nn.Module, l: torch.Tensor, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The range of act'(x) over [l, u] (act' is even and unimodal for tanh / sigmoid)."""
    if isinstance(layer, nn.ReLU):
        return (l > 0).to(l.dtype), (u > 0).to(l.dtype)
    if isinstance(layer, nn.Tanh):
        d = lambda x: 1 - torch.tanh(x) ** 2  # noqa: E731
    else:
        d = lambda x: torch.sigmoid(x) * (1 - torch.sigmoid(x))  # noqa: E731
    nearest = torch.where((l <= 0) & (u >= 0), torch.zeros_like(l), torch.minimum(l.abs(), u.abs()))
    farthest = torch.maximum(l.abs(), u.abs())
    return d(farthest), d(nearest)


def local_lipschitz(layers: list[nn.Module], lo: torch.Tensor, hi: torch.Tensor) -> torch.Tensor:
    """A certified bound on the l2 Lipschitz constant over each box ([K]).

    The Jacobian ``W_L D_{L-1} ... D_1 W_1`` is enclosed in an interval matrix using the activation-derivative
    ranges implied by CROWN's pre-activation bounds (stable ReLUs have an exact 0 or 1); every Jacobian in it has
    spectral norm at most that of the entrywise maximum |J|. The result is capped by the spectral product.
    """
    lo, hi = lo.double(), hi.double()
    bounds = iter(hidden_bounds(layers, lo, hi))
    J_lo = J_hi = None
    for layer in layers:
        if isinstance(layer, nn.Linear):
            W = layer.weight.detach().double()
            if J_lo is None:
                J_lo = J_hi = W.expand(lo.shape[0], *W.shape)
            else:
                c, r = (J_lo + J_hi) / 2, (J_hi - J_lo) / 2
                c, r = W @ c, W.abs() @ r
                J_lo, J_hi = c - r, c + r
        else:
            d_lo, d_hi = _derivative_range(layer, *next(bounds))
            d_lo, d_hi = d_lo.unsqueeze(-1), d_hi.unsqueeze(-1)  # scale rows of J (diag on the left), d >= 0
            products = torch.stack([d_lo * J_lo, d_lo * J_hi, d_hi * J_lo, d_hi * J_hi])
            J_lo, J_hi = products.amin(0), products.amax(0)
    magnitude = torch.maximum(J_lo.abs(), J_hi.abs())
    return torch.linalg.matrix_norm(magnitude, ord=2).clamp_max(spectral_product(layers))


def sampled_lower_bound(layers: list[nn.Module], lo: torch.Tensor, hi: torch.Tensor, samples: int = 10_000,
                        seed: int = 0) -> float:
    """max over uniform samples of the box of ||du/ds||_2: a lower bound on the Lipschitz constant."""
    return sampled_lipschitz_lower_bound(nn.Sequential(*layers), lo.double(), hi.double(), samples, seed)
