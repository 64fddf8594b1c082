"""The 3D polynomial system (Sassi et al. 2017, example 15), forward Euler as printed:
x' = y + 0.5 z^2, y' = z, z' = u.

The authors' released code drops the ``x + tau * (.)`` of the first equation, so
the paper's 3D figures do not hold for these equations (see docs/design.md).
"""

import logging

import numpy as np
import torch
from scipy import sparse
from scipy.optimize import linprog

log = logging.getLogger("cocktail")


def dynamics(s: torch.Tensor, u: torch.Tensor, tau: float) -> torch.Tensor:
    x, y, z = s.unbind(-1)
    u = u[..., 0]
    return torch.stack((x + tau * (y + 0.5 * z**2), y + tau * z, z + tau * u), dim=-1)


class Chain:
    """The step's chain as affine maps from the controls u_0..u_{T-1} to z_k, y_k and to x_k without its
    ``tau / 2 * sum_j z_j^2`` (k = 0..T), ``[T+1, T]``; the initial state enters through :meth:`constants`."""

    def __init__(self, horizon: int, tau: float):
        self.T, self.tau = horizon, tau
        self.z, self.y, self.x = (np.zeros((horizon + 1, horizon)) for _ in range(3))
        for k in range(horizon):
            self.x[k + 1] = self.x[k] + tau * self.y[k]
            self.y[k + 1] = self.y[k] + tau * self.z[k]
            self.z[k + 1] = self.z[k]
            self.z[k + 1, k] += tau
        self.prefix = np.tril(np.ones((horizon, horizon)))  # row k-1 sums the terms j = 0..k-1: x_k's z^2 terms
        self.box = np.vstack([self.z[1:], -self.z[1:], self.y[1:], -self.y[1:]])  # :meth:`box_rows`' A
        self.box.flags.writeable = False  # shared by every state's LP: a caller's in-place edit would corrupt them all
        self._relaxations = {}  # (z_lo, z_hi, tangents) -> the LP's rows (:meth:`relaxation`)

    def constants(self, s: np.ndarray):
        """x_k (without z^2), y_k, z_k under zero controls from ``s``."""
        T, tau, (x, y, z) = self.T, self.tau, s
        zc, yc, xc = np.full(T + 1, z), np.zeros(T + 1), np.zeros(T + 1)
        yc[0], xc[0] = y, x
        for k in range(T):
            xc[k + 1] = xc[k] + tau * yc[k]
            yc[k + 1] = yc[k] + tau * zc[k]
        return xc, yc, zc

    def box_rows(self, s: np.ndarray, lo: np.ndarray, hi: np.ndarray):
        """lo <= (y_k, z_k) <= hi for k = 1..T, as ``A u <= b``."""
        _, yc, zc = self.constants(s)
        b = np.concatenate([hi[2] - zc[1:], zc[1:] - lo[2], hi[1] - yc[1:], yc[1:] - lo[1]])
        return self.box, b

    def relaxation(self, z_lo: float, z_hi: float, tangents: int) -> sparse.csr_matrix:
        """The rows ``A`` of :meth:`infeasible`'s LP over (u_0..u_{T-1}, w_1..w_{T-1}): the same for every state (only
        ``b`` depends on it), so built once per z-range. Box rows on (y, z), then x_k <= and >=, then ``w_j >= 2 p z_j -
        p^2`` at each tangent point p, then the secant ``w_j <= (lo + hi) z_j - lo hi``."""
        key = (z_lo, z_hi, tangents)
        if key not in self._relaxations:
            T, nw = self.T, self.T - 1  # w_1..w_{T-1}; z_0 is known, so its square is a constant
            sums = 0.5 * self.tau * self.prefix[:, 1:]  # x_k's coefficient on w_j
            rows = [np.hstack([self.box, np.zeros((len(self.box), nw))]), np.hstack([self.x[1:], sums]),
                    np.hstack([-self.x[1:], -sums])]
            rows += [np.hstack([2 * p * self.z[1:T], -np.eye(nw)]) for p in np.linspace(z_lo, z_hi, tangents)]
            rows.append(np.hstack([-(z_lo + z_hi) * self.z[1:T], np.eye(nw)]))
            self._relaxations[key] = sparse.csr_matrix(np.vstack(rows))
        return self._relaxations[key]

    def infeasible(self, s: np.ndarray, lo: np.ndarray, hi: np.ndarray, u_lo: float, u_hi: float,
                   tangents: int = 9) -> bool:
        """No controls in [u_lo, u_hi] keep the trajectory from ``s`` in the box [lo, hi] for T steps (a proof).

        A linear relaxation, so its infeasibility (HiGHS) is a proof: ``w_j`` stands in for ``z_j^2`` between the
        tangents at ``tangents`` points of [lo_z, hi_z] and the secant over it, which bound z^2 wherever z stays in
        X; every safe sequence of the plant, with ``w_j = z_j^2``, is feasible. 9 tangents prove what 21 do on 296 of
        296 threed states (docs/results.md), in two thirds of the time. HiGHS's presolve is off: on this small LP it
        halves the time and proves the same (600 of 600 states)."""
        T, tau = self.T, self.tau
        xc, _, zc = self.constants(s)
        _, b_box = self.box_rows(s, lo, hi)
        x_const = xc[1:] + 0.5 * tau * zc[0] ** 2
        z_lo, z_hi = lo[2], hi[2]
        b = [b_box, hi[0] - x_const, x_const - lo[0]]
        b += [p * p - 2 * p * zc[1:T] for p in np.linspace(z_lo, z_hi, tangents)]
        b.append((z_lo + z_hi) * zc[1:T] - z_lo * z_hi)
        r = linprog(np.zeros(2 * T - 1), A_ub=self.relaxation(z_lo, z_hi, tangents), b_ub=np.concatenate(b),
                    bounds=[(u_lo, u_hi)] * T + [(0.0, None)] * (T - 1), method="highs", options={"presolve": False})
        if r.status not in (0, 2):
            raise RuntimeError(f"HiGHS gave status {r.status} ({r.message}) for the state {s}")
        return r.status == 2


def unsaveable(plant, states: torch.Tensor) -> torch.Tensor:
    """Which ``states`` ``[B, 3]`` no control sequence keeps in X for the horizon: threed's own proof
    (``system.unsaveable``), one LP per state (:meth:`Chain.infeasible`; 33-73 ms each on this project's machine, so
    :func:`cocktail.closed_loop.saveable_states` asks it only of the states cheaper tests leave). It proves 12.4 % of
    X0 where intervals prove 9.4 %. With a disturbance it proves nothing: the relaxation leaves the disturbance out."""
    if bool((plant.disturbance != 0).any()):
        log.warning("threed's unsaveable proof leaves the disturbance out: it proves nothing on this plant")
        return torch.zeros(len(states), dtype=torch.bool)
    cfg = plant.cfg
    lo, hi = np.asarray(cfg.safe.low, dtype=float), np.asarray(cfg.safe.high, dtype=float)
    chain = Chain(int(cfg.horizon), float(cfg.tau))
    u_lo, u_hi = float(cfg.control.low[0]), float(cfg.control.high[0])
    proofs = [chain.infeasible(s, lo, hi, u_lo, u_hi) for s in states.double().numpy()]  # an LP each: no batch form
    return torch.tensor(proofs, dtype=torch.bool)
