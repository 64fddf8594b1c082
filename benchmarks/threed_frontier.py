"""How safe can any controller be on threed? A bracket on the best possible S_r over given initial states.

    python benchmarks/threed_frontier.py [--states 5000] [--seed 777] [--warm RUN/controllers/direct.onnx] [--margin 0]
        [--horizon 100] [--save FILE.pt]

On threed (x+ = x + tau (y + z^2 / 2), y+ = y + tau z, z+ = z + tau u, |u| <= 10, X = X0 = [-0.5, 0.5]^3, no
disturbance, 100 steps), an initial state is *saveable* when some control sequence keeps the trajectory in X for the
whole horizon. The share of saveable states bounds the S_r of every controller, feedback or not, from above. This
script brackets it per state:

- **Lower bound (a safe sequence found).** Open-loop shooting: Adam on the 100 controls of every state at once (as
  ``10 tanh(v)``), started from a controller's own controls (``--warm``) or zero. Then, for the states still unsafe
  but not proved unsaveable, sequential linear programming over an *inner* approximation of the safe set: the
  quadratic ``z^2`` of x's step is replaced by its tangent at the current trajectory (a lower bound of ``z^2``, so
  ``x >= -0.5`` of the linear model implies it of the plant) and by the secant over a trust region
  ``|z - z_ref| <= delta`` (an upper bound, so ``x <= 0.5`` implies it too). Every sequence the LP finds is safe on
  the plant by construction; each is also simulated on the plant's own ``dynamics`` and counted only if it is safe.
- **Upper bound (proved unsaveable).** A linear relaxation of the same constraints: ``w_j`` stands in for
  ``z_j^2`` between the tangents at 21 points of [-0.5, 0.5] and the secant 0.25 (valid while |z| <= 0.5, which
  X requires). Every safe sequence of the plant is feasible for it, so an infeasible LP (HiGHS) proves the state
  unsaveable.

The states are drawn as ``benchmarks/resimulate.py`` draws them (uniform in X0, ``torch.Generator`` seed), so the
bracket is on exactly the states of its tables. ``--save`` writes the states, the sequences found, and which are safe
and which proved unsaveable. ``--margin m`` asks the same of X shrunk to ``(1 - m)`` of its half-width (the states
still start anywhere in X0): how much of X0 a controller with a robustness margin can keep.
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np
import onnxruntime
import torch
from scipy.optimize import linprog

from cocktail.io import save_torch
from cocktail.systems.threed import Chain, dynamics

TAU, U_MAX, HALF = 0.05, 10.0, 0.5


def initial_states(n: int, seed: int) -> torch.Tensor:
    """Uniform in X0, drawn exactly as benchmarks/resimulate.py draws its fresh states."""
    g = torch.Generator().manual_seed(seed)
    return -HALF + 2 * HALF * torch.rand((n, 3), generator=g)


def rollout(s0: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """The states s_1..s_T ``[B, T, 3]`` of the open-loop sequences ``u`` ``[B, T]`` on the plant's own dynamics."""
    s, out = s0, []
    for t in range(u.shape[1]):
        s = dynamics(s, u[:, t:t + 1], TAU)
        out.append(s)
    return torch.stack(out, 1)


def safe(s0: torch.Tensor, u: torch.Tensor, bound: float = HALF) -> torch.Tensor:
    """Whether every state s_1..s_T stays within ``bound`` of the origin (X: 0.5) in every coordinate."""
    return (rollout(s0, u).abs() <= bound).all(-1).all(-1)


def controller_controls(path: str, s0: torch.Tensor, horizon: int) -> torch.Tensor:
    """The controls ``[B, horizon]`` an exported controller applies along its own closed loop from ``s0``."""
    session = onnxruntime.InferenceSession(path, providers=["CPUExecutionProvider"])
    s, us = s0, []
    for _ in range(horizon):
        u = torch.from_numpy(session.run(None, {"state": s.float().numpy()})[0]).to(s.dtype).clamp(-U_MAX, U_MAX)
        us.append(u[:, 0])
        s = dynamics(s, u, TAU)
    return torch.stack(us, 1)


def shoot(s0: torch.Tensor, u0: torch.Tensor, iterations: int, bound: float = HALF, lr: float = 0.05,
          margin: float = 0.01):
    """Adam on every state's sequence at once; returns the best sequences and which are safe."""
    v = torch.atanh((u0 / U_MAX).clamp(-0.999, 0.999)).clone().requires_grad_()
    opt = torch.optim.Adam([v], lr=lr)
    best, ok = u0.clone(), safe(s0, u0, bound)
    for it in range(iterations):
        s = rollout(s0, U_MAX * torch.tanh(v))
        loss = torch.relu(s.abs() - (bound - margin)).square().sum()
        opt.zero_grad()
        loss.backward()
        opt.step()
        if (it + 1) % 100 == 0 or it + 1 == iterations:
            with torch.no_grad():
                u = U_MAX * torch.tanh(v)
                new = safe(s0, u, bound) & ~ok
                best[new], ok = u[new], ok | new
    return best, ok


class Frontier(Chain):
    """threed's chain (:class:`cocktail.systems.threed.Chain`) within ``[-bound, bound]^3``: its proof of
    unsaveability, and an inner LP that finds safe sequences."""

    def __init__(self, horizon: int, bound: float = HALF):
        super().__init__(horizon, TAU)
        self.bound = bound  # the half-width the states must stay within (X's, or X shrunk by a margin)
        self.lo, self.hi = np.full(3, -bound), np.full(3, bound)

    def unsaveable(self, s: np.ndarray) -> bool:
        return self.infeasible(s, self.lo, self.hi, -U_MAX, U_MAX, tangents=21)

    def inner_lp(self, s: np.ndarray, u: np.ndarray, iterations: int = 30, delta: float = 0.1):
        """Sequential LP over an inner approximation of the safe sequences around ``u``: a sequence with zero slack is
        safe on the plant. Returns it, or None."""
        T = self.T
        xc, _, zc = self.constants(s)
        a_lin, b_lin = self.box_rows(s, self.lo, self.hi)
        for _ in range(iterations):
            ref = zc[:T] + self.z[:T] @ u  # z_0..z_{T-1} of the current sequence
            slope = 2 * ref[:, None] * self.z[:T]  # tangent of z^2 at ref: 2 ref z - ref^2 <= z^2
            offset = 2 * ref * zc[:T] - ref ** 2
            slope[0], offset[0] = 0.0, zc[0] ** 2  # z_0 is fixed: its square is exact
            gap = np.full(T, delta ** 2)  # secant over |z - ref| <= delta lies delta^2 above the tangent
            gap[0] = 0.0
            x_u = self.x[1:] + 0.5 * TAU * self.prefix @ slope
            x_c = xc[1:] + 0.5 * TAU * self.prefix @ offset
            x_gap = 0.5 * TAU * self.prefix @ gap
            trust = self.z[1:T]
            a = np.vstack([a_lin, x_u, -x_u, trust, -trust])
            b = np.concatenate([b_lin, self.bound - x_c - x_gap, self.bound + x_c,
                                delta + ref[1:] - zc[1:T], delta - ref[1:] + zc[1:T]])
            slack = np.ones((len(a), 1))
            slack[len(a_lin) + 2 * T:] = 0.0  # the trust region is hard; the safety rows get the slack
            cost = np.zeros(T + 1)
            cost[-1] = 1.0
            r = linprog(cost, A_ub=np.hstack([a, -slack]), b_ub=b, bounds=[(-U_MAX, U_MAX)] * T + [(0, None)],
                        method="highs")
            if r.status != 0:
                return None
            u = r.x[:T]
            if r.x[-1] <= 1e-9:
                return u
            delta = max(0.7 * delta, 0.01)
        return None


def bracket(s0: torch.Tensor, u0: torch.Tensor, iterations: int, bound: float = HALF) -> dict:
    t0 = time.perf_counter()
    u, ok = shoot(s0, u0, iterations, bound)
    shot = ok.clone()
    chain, proved = Frontier(u0.shape[1], bound), torch.zeros(len(s0), dtype=torch.bool)
    for i in torch.nonzero(~ok).flatten().tolist():
        s = s0[i].double().numpy()
        if chain.unsaveable(s):
            proved[i] = True
            continue
        found = chain.inner_lp(s, u[i].double().numpy())
        if found is not None:
            cand = torch.from_numpy(found).to(u.dtype)[None]
            if safe(s0[i:i + 1], cand, bound).item():  # counted only if the plant itself keeps it in X
                u[i], ok[i] = cand[0], True
    n, warm = len(s0), safe(s0, u0, bound)
    rescued = ok & ~warm  # how close to X's edge the sequences the warm start did not have must go
    peak = rollout(s0[rescued], u[rescued]).abs().amax((1, 2)) / HALF if rescued.any() else torch.full((1,), math.nan)
    return {"states": n, "warm_start_safe": warm.float().mean().item(), "rescued_peak": peak.median().item(),
            "shooting_safe": shot.float().mean().item(), "found_safe": ok.float().mean().item(),
            "proved_unsaveable": proved.float().mean().item(), "undecided": (~ok & ~proved).float().mean().item(),
            "upper_bound": 1 - proved.float().mean().item(), "seconds": time.perf_counter() - t0,
            "controls": u, "safe": ok, "unsaveable": proved}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--states", type=int, default=5000)
    parser.add_argument("--seed", type=int, default=777)
    parser.add_argument("--warm", help="an exported controller (ONNX) whose closed-loop controls start the shooting")
    parser.add_argument("--horizon", type=int, default=100, help="threed's is 100; longer asks what stays saveable")
    parser.add_argument("--margin", type=float, default=0.0,
                        help="keep the states within (1 - margin) of X's half-width: how much a robustness margin costs")
    parser.add_argument("--iterations", type=int, default=1000)
    parser.add_argument("--save", help="write the states, the found sequences and their safe flags here (torch)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    s0 = initial_states(args.states, args.seed).double()
    u0 = (controller_controls(args.warm, s0, args.horizon) if args.warm
          else torch.zeros(len(s0), args.horizon, dtype=s0.dtype))
    r = bracket(s0, u0, args.iterations, HALF * (1 - args.margin))
    if args.save:
        save_torch({k: r[k] for k in ("controls", "safe", "unsaveable")} | {"states": s0}, args.save)
    pct = lambda k: f"{100 * r[k]:.2f}"  # noqa: E731
    print(f"| states (seed {args.seed}, {args.horizon} steps, margin {args.margin}) | warm start | shooting | safe sequence found (lower bound) | "
          f"proved unsaveable | undecided | upper bound | peak |s| / 0.5 of the sequences the warm start lost (median) | "
          f"time (s) |\n|---|---|---|---|---|---|---|---|---|\n"
          f"| {r['states']} | {pct('warm_start_safe')} | {pct('shooting_safe')} | **{pct('found_safe')}** | "
          f"{pct('proved_unsaveable')} | {pct('undecided')} | **{pct('upper_bound')}** | {r['rescued_peak']:.4f} | "
          f"{r['seconds']:.0f} |")


if __name__ == "__main__":
    main()
