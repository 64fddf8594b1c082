"""Continuous-time plants: ``ds/dt = rhs(s, u, **params)`` with u held over each control period tau.

* :func:`rk4_step`: the simulated step, classical Runge-Kutta with ``substeps`` steps per period (differentiable, so
  attacks, ``refine`` and ``direct`` work through it as through a discrete plant);
* :func:`flow_enclosure`: the verified step, an affine form containing the exact flow of the ODE (not of RK4) over
  one period, for every state of a zonotope and every control of its enclosure. So a reach or certified verdict on
  such a plant is a verdict about the ODE.

The enclosure, per substep of length h: an a-priori box D with ``[0, h] * rhs(Z + D) within D`` (Picard), so every
trajectory from Z stays in Z + D over the substep; then the Taylor expansion of the flow with its Lagrange remainder,
the lower terms evaluated over Z in affine arithmetic (which keeps the correlation with Z's symbols, so the
contraction of a stabilised loop is not lost) and only the last over Z + D. The time derivatives come from the
plant's own right-hand side by dual numbers (:mod:`cocktail.dual`); order 2 pays ``h^3`` per substep where a first
order enclosure pays ``h^2``, so ten substeps do what a first-order enclosure needs hundreds for.
"""

from __future__ import annotations

import math
from typing import Callable

import torch

from cocktail.affine import Affine, NotEnclosable
from cocktail.dual import Dual


def rk4_step(rhs: Callable, state, u, tau: float, substeps: int, **params):
    h = tau / substeps
    for _ in range(substeps):
        k1 = rhs(state, u, **params)
        k2 = rhs(state + (h / 2) * k1, u, **params)
        k3 = rhs(state + (h / 2) * k2, u, **params)
        k4 = rhs(state + h * k3, u, **params)
        state = state + (h / 6) * (k1 + 2 * k2 + 2 * k3 + k4)
    return state


def _hull_with_zero(lo: torch.Tensor, hi: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    return torch.minimum(lo, torch.zeros_like(lo)), torch.maximum(hi, torch.zeros_like(hi))


def _plus_box(Z: Affine, lo: torch.Tensor, hi: torch.Tensor) -> Affine:
    """Z + [lo, hi], the box as independent remainder."""
    return Affine(Z.c + (lo + hi) / 2, Z.G, Z.r + (hi - lo) / 2)


def time_derivatives(rhs: Callable, u, order: int, **params) -> list[Callable]:
    """``[s', s'', ...]`` (``order`` of them) as functions of the state, u held: ``s^(k+1) = J_{s^(k)} f``, each
    the tangent of the previous one along ``f`` (:class:`~cocktail.dual.Dual`, nested for the higher ones)."""
    f = lambda x: rhs(x, u, **params)  # noqa: E731
    derivatives = [f]
    for _ in range(order - 1):
        derivatives.append(lambda x, g=derivatives[-1]: g(Dual(x, f(x))).d)
    return derivatives


def flow_enclosure(rhs: Callable, Z: Affine, u: Affine, tau: float, substeps: int, iterations: int = 10,
                   order: int = 2, **params) -> Affine:
    """An affine form containing the ODE's state after one period tau, from every state of Z under every control
    of u (held constant). A box ([K] rows) whose a-priori enclosure does not settle in ``iterations`` (too wide a set
    for the substep) gets an unbounded enclosure, so it is never proved safe.

    Per substep, the Taylor expansion of order ``order`` with its Lagrange remainder: ``x(h) = sum_{j<k} h^j/j!
    x^(j)(0) + h^k/k! x^(k)(xi)``, the lower terms over Z (they keep its symbols), the last over the a-priori set
    ``Z + D``, which holds ``x(xi)``: the a-priori box enters only at order h^k, so the error of a substep falls from
    h^2 (``order=1``) to h^(k+1). A right-hand side with a non-smooth operation (abs, clamp) has no Lagrange
    remainder here and is enclosed at first order."""
    try:
        if order > 1:
            time_derivatives(rhs, u, order, **params)[-1](Z)
    except NotEnclosable:
        order = 1
    derivatives = time_derivatives(rhs, u, order, **params)
    h = tau / substeps
    lost = torch.zeros(Z.c.shape[0], dtype=torch.bool)
    for _ in range(substeps):
        lo, hi = _hull_with_zero(*(h * b for b in rhs(Z, u, **params).box()))
        settled = torch.zeros_like(lost)
        D_lo, D_hi = lo, hi
        for _ in range(iterations):
            # inflate the candidate, then check Picard's condition [0, h] rhs(Z + D) within D, row by row
            pad = 0.1 * (hi - lo) + 1e-12
            cand_lo, cand_hi = torch.where(settled[:, None], D_lo, lo - pad), torch.where(settled[:, None], D_hi, hi + pad)
            f_lo, f_hi = rhs(_plus_box(Z, cand_lo, cand_hi), u, **params).box()
            lo, hi = _hull_with_zero(h * f_lo, h * f_hi)
            settled = settled | ((lo >= cand_lo) & (hi <= cand_hi)).all(-1)
            D_lo, D_hi = cand_lo, cand_hi
            if bool(settled.all()):
                break
        lost |= ~settled
        step = derivatives[-1](_plus_box(Z, D_lo, D_hi)) * (h**order / math.factorial(order))
        for j, derivative in enumerate(derivatives[:-1], start=1):
            step = step + derivative(Z) * (h**j / math.factorial(j))
        Z = Z + step
    if lost.any():  # no sound enclosure for these rows: the whole space
        keep = ~lost[:, None]
        Z = Affine(torch.where(keep, Z.c, 0.0), torch.where(keep[..., None], Z.G, 0.0),
                   torch.where(keep, Z.r, torch.inf))
    return Z
