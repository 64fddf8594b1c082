"""Lipschitz constants of a controller, all in one place.

* :func:`spectral_product`: the paper's L, the product of the layers' spectral norms (an upper bound);
* :func:`local_lipschitz`: a certified bound over a box, from CROWN's pre-activation bounds (tighter);
* :func:`sampled_lower_bound`: the largest Jacobian norm over samples (a lower bound), so the gap is visible.

L is reported in two units: physical (u in the plant's units) and normalised (u / u_max, the unit of the paper's
Table I, whose actors end in tanh and are scaled afterwards): ``normalised = physical / max |u_max|``.

Example:
    >>> import torch
    >>> from torch import nn
    >>> layer = nn.Linear(2, 1)
    >>> with torch.no_grad():
    ...     _ = layer.weight.copy_(torch.tensor([[3.0, 4.0]]))
    >>> round(spectral_product([layer]), 6)
    5.0
"""

from __future__ import annotations

import torch
from torch import nn

from cocktail.nets import as_layers
from cocktail.systems import sample_box
from cocktail.verify.bounds import hidden_bounds

# Lipschitz constant of each activation (the paper's footnote: ReLU and Tanh 1, Sigmoid 1/4).
ACTIVATION_LIPSCHITZ = {nn.ReLU: 1.0, nn.Tanh: 1.0, nn.Sigmoid: 0.25}
# Float64 round-off in a certified bound is absorbed by rounding it up by this relative margin.
ROUND_UP = 1e-9


def spectral_product(layers) -> float:
    """prod_i ||W_i||_2 times each activation's Lipschitz constant: an upper bound on the l2 Lipschitz constant."""
    bound = 1.0
    for layer in layers:
        if isinstance(layer, nn.Linear):
            bound *= torch.linalg.matrix_norm(layer.weight.detach(), ord=2).item()
        else:
            bound *= ACTIVATION_LIPSCHITZ[type(layer)]
    return bound


def differentiable_spectral_product(controller: nn.Module) -> torch.Tensor:
    """:func:`spectral_product` of a controller's modules as a tensor with gradients (for a Lipschitz penalty)."""
    bound = torch.ones(())
    for m in controller.modules():
        if isinstance(m, nn.Linear):
            bound = bound * torch.linalg.matrix_norm(m.weight, ord=2)
        elif type(m) in ACTIVATION_LIPSCHITZ:
            bound = bound * ACTIVATION_LIPSCHITZ[type(m)]
    return bound


def controller_spectral_product(controller: nn.Module) -> float | None:
    """The paper's L of a single network in physical units; ``None`` for mixtures and polynomials."""
    try:
        return spectral_product(as_layers(controller))
    except TypeError:
        return None


def lipschitz_entry(controller: nn.Module, low: torch.Tensor, high: torch.Tensor, u_max: float) -> dict:
    """Both units of the spectral product and the sampled lower bound over the box, for results.json.

    A mixture (A_W, A_S) is no single network: its entries are ``None``.
    """
    if getattr(controller, "mixture", False):
        return {"spectral_product": None, "spectral_product_normalised": None, "sampled_lower": None}
    upper = controller_spectral_product(controller)
    return {
        "spectral_product": upper,
        "spectral_product_normalised": None if upper is None else upper / u_max,
        "sampled_lower": sampled_lower_bound(controller, low, high),
    }


def sampled_lower_bound(controller, low: torch.Tensor, high: torch.Tensor, samples: int = 10_000,
                        seed: int = 0) -> float | None:
    """max over uniform samples of the box of ||du/ds||_2: a lower bound on the Lipschitz constant.

    ``controller`` is a module or a list of layers; ``None`` for a controller without gradients (ONNX).
    """
    if isinstance(controller, list):
        controller, low, high = nn.Sequential(*controller), low.double(), high.double()
    if not getattr(controller, "differentiable", True):
        return None
    s = sample_box(low, high, samples, torch.Generator().manual_seed(seed)).to(low.dtype)
    jac = torch.func.vmap(torch.func.jacrev(lambda x: controller(x.unsqueeze(0)).squeeze(0)))(s)  # [N, m, n]
    return torch.linalg.matrix_norm(jac.detach(), ord=2).max().item()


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
    spectral norm at most that of the entrywise maximum |J|. The result is capped by the spectral product and
    rounded up by :data:`ROUND_UP` so float64 round-off cannot put it below a true constant.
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
    bound = torch.linalg.matrix_norm(magnitude, ord=2).clamp_max(spectral_product(layers))
    return bound * (1 + ROUND_UP)
