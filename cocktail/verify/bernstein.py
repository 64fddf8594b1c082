"""ReachNN's construction: a Bernstein polynomial approximation of the controller with a sound error bound.

On a box, ``B_d(x) = sum_k kappa(grid_k) prod_j C(d, k_j) t_j^k_j (1 - t_j)^(d - k_j)`` with ``t`` the coordinates
scaled to [0, 1]. The error bound is ``eps = max_grid |kappa - B_d| + (L_kappa + L_B) * h / 2``: every point of the
box is within h/2 (half the diagonal of an evaluation-grid cell) of a grid point, and ``kappa - B_d`` is
``L_kappa + L_B``-Lipschitz, with L_kappa the certified local bound of the network on the box and L_B bounded by the
Bernstein coefficients of B's partial derivatives. Boxes are bisected until eps is below the target.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import torch
from torch import nn

from cocktail.verify.bounds import forward
from cocktail.verify.lipschitz import local_lipschitz


def _grid(lo: torch.Tensor, hi: torch.Tensor, points: int) -> torch.Tensor:
    """[K, points^n, n]: the tensor grid of each box."""
    n = lo.shape[-1]
    t = torch.linspace(0, 1, points, dtype=torch.float64)
    mesh = torch.stack(torch.meshgrid(*[t] * n, indexing="ij"), -1).reshape(-1, n)
    return lo.unsqueeze(1) + (hi - lo).unsqueeze(1) * mesh


def _basis(t: torch.Tensor, degree: int) -> torch.Tensor:
    """Bernstein basis ``C(d,k) t^k (1-t)^(d-k)``, k = 0..d, for t of any shape: [..., d+1]."""
    k = torch.arange(degree + 1, dtype=t.dtype)
    binom = torch.tensor([math.comb(degree, i) for i in range(degree + 1)], dtype=t.dtype)
    t = t.unsqueeze(-1)
    return binom * t**k * (1 - t) ** (degree - k)


def bernstein_eval(coeffs: torch.Tensor, lo, hi, x: torch.Tensor, degree: int) -> torch.Tensor:
    """B(x) for points x [K, P, n] in boxes [K, n]; coeffs [K, (d+1)^n] in meshgrid ('ij') order."""
    n = lo.shape[-1]
    t = ((x - lo.unsqueeze(1)) / (hi - lo).unsqueeze(1)).clamp(0, 1)
    basis = _basis(t, degree)  # [K, P, n, d+1]
    out = coeffs.reshape(coeffs.shape[0], 1, *[degree + 1] * n)
    for j in range(n):  # contract one dimension at a time
        b = basis[:, :, j]  # [K, P, d+1]
        out = (out * b.reshape(*b.shape, *[1] * (n - 1 - j))).sum(2)
    return out


def _derivative_bound(coeffs: torch.Tensor, lo, hi, degree: int) -> torch.Tensor:
    """An upper bound of ||grad B||_2 on each box from the Bernstein coefficients of the partial derivatives."""
    n = lo.shape[-1]
    c = coeffs.reshape(coeffs.shape[0], *[degree + 1] * n)
    parts = []
    for j in range(n):
        diff = degree * c.diff(dim=1 + j) / (hi - lo)[:, j].reshape(-1, *[1] * n)
        parts.append(diff.abs().flatten(1).amax(1))
    return torch.stack(parts, -1).norm(dim=-1)


@dataclass
class BernsteinResult:
    epsilon: float
    degree: int
    partitions: int
    time_s: float
    target: float
    reached_target: bool


def error_bounds(layers: list[nn.Module], lo: torch.Tensor, hi: torch.Tensor, degree: int, points: int,
                 chunk_points: int = 500_000) -> torch.Tensor:
    """The sound error bound eps of the degree-d Bernstein approximation on each box ([K]), in memory-bounded chunks."""
    per_box = points ** lo.shape[-1]
    chunk = max(1, chunk_points // per_box)
    out = []
    with torch.no_grad():
        for i in range(0, lo.shape[0], chunk):
            b_lo, b_hi = lo[i:i + chunk], hi[i:i + chunk]
            coeffs = forward(layers, _grid(b_lo, b_hi, degree + 1))[..., 0]
            grid = _grid(b_lo, b_hi, points)
            err = (forward(layers, grid)[..., 0] - bernstein_eval(coeffs, b_lo, b_hi, grid, degree)).abs()
            cell_diag = ((b_hi - b_lo) / (points - 1)).norm(dim=-1)
            lip = local_lipschitz(layers, b_lo, b_hi) + _derivative_bound(coeffs, b_lo, b_hi, degree)
            out.append(err.amax(1) + lip * cell_diag / 2)
    return torch.cat(out)


def approximate(layers: list[nn.Module], lo: torch.Tensor, hi: torch.Tensor, degree: int, target: float,
                max_partitions: int = 4096, grid_points: int | None = None,
                max_points: int | None = None) -> BernsteinResult:
    """Bernstein approximation of the network on [lo, hi] ([n]), partitioned until the error bound <= target, or
    until the next round of bisections would pass ``max_partitions`` boxes or ``max_points`` grid points in all (a
    box's error bound costs ``grid_points^n`` network evaluations: the cap that binds from 4-D on)."""
    start = time.perf_counter()
    points = grid_points or 2 * degree + 1
    boxes_lo, boxes_hi = lo.double().unsqueeze(0), hi.double().unsqueeze(0)
    eps = error_bounds(layers, boxes_lo, boxes_hi, degree, points)
    n = lo.numel()
    cap = max_partitions if max_points is None else min(max_partitions, max_points // points**n)
    while True:
        bad = eps > target
        if not bad.any() or len(boxes_lo) + int(bad.sum()) * (2**n - 1) > cap:
            break
        # bisect the failing boxes along every dimension at once (2^n children each); only the children are bounded
        split_lo, split_hi = _bisect_all(boxes_lo[bad], boxes_hi[bad])
        eps = torch.cat([eps[~bad], error_bounds(layers, split_lo, split_hi, degree, points)])
        boxes_lo, boxes_hi = torch.cat([boxes_lo[~bad], split_lo]), torch.cat([boxes_hi[~bad], split_hi])
    worst = eps.max().item()
    return BernsteinResult(worst, degree, len(boxes_lo), time.perf_counter() - start, target, worst <= target)


def _bisect_all(lo: torch.Tensor, hi: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    n = lo.shape[-1]
    mid = (lo + hi) / 2
    corners = torch.stack(torch.meshgrid(*[torch.tensor([0, 1])] * n, indexing="ij"), -1).reshape(-1, n).bool()
    new_lo = torch.where(corners.unsqueeze(0), mid.unsqueeze(1), lo.unsqueeze(1)).reshape(-1, n)
    new_hi = torch.where(corners.unsqueeze(0), hi.unsqueeze(1), mid.unsqueeze(1)).reshape(-1, n)
    return new_lo, new_hi
