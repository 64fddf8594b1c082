"""Continuous-time plants: ``ds/dt = rhs(s, u, **params)`` with u held over each control period tau.

* :func:`rk4_step`: the simulated step, classical Runge-Kutta with ``substeps`` steps per period (differentiable, so
  attacks, ``refine`` and ``direct`` work through it as through a discrete plant);
* :func:`flow_enclosure`: the verified step, an affine form containing the exact flow of the ODE (not of RK4) over
  one period, for every state of a zonotope and every control of its enclosure. So a reach or certified verdict on
  such a plant is a verdict about the ODE.

The enclosure, per substep of length h: an a-priori box D with ``[0, h] * rhs(Z + D) within D`` (Picard), so every
trajectory from Z stays in Z + D over the substep; then ``x(h) = x0 + int_0^h rhs(x(t)) dt`` lies in
``Z + h * rhs(Z + D)`` evaluated in affine arithmetic, which keeps the correlation with Z's symbols (the contraction
of a stabilised loop is not lost) and pays only ``h * width(rhs over D)`` per substep.
"""

from __future__ import annotations

from typing import Callable

import torch

from cocktail.affine import Affine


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


def flow_enclosure(rhs: Callable, Z: Affine, u: Affine, tau: float, substeps: int, iterations: int = 10,
                   **params) -> Affine:
    """An affine form containing the ODE's state after one period tau, from every state of Z under every control
    of u (held constant). A box ([K] rows) whose a-priori enclosure does not settle in ``iterations`` (too wide a set
    for the substep) gets an unbounded enclosure, so it is never proved safe."""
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
        F = rhs(_plus_box(Z, D_lo, D_hi), u, **params)
        Z = Affine(Z.c + h * F.c, Z.G + h * F.G, Z.r + h * F.r)
    if lost.any():  # no sound enclosure for these rows: the whole space
        keep = ~lost[:, None]
        Z = Affine(torch.where(keep, Z.c, 0.0), torch.where(keep[..., None], Z.G, 0.0),
                   torch.where(keep, Z.r, torch.inf))
    return Z
