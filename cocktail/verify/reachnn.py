"""The six ReachNN closed-loop benchmarks (Huang et al., ReachNN, TECS 2019; used again by POLAR and POLAR-Express)
as ODE right-hand sides, ``ds/dt = rhs(s, u)``, for ``benchmarks/reachnn_benchmarks.py``.

Only the equations are here; the benchmarks' networks are the tools' (GPL) and are read from a path the user gives.
Each right-hand side runs on tensors (simulation) and on affine forms (verification), like every plant here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from omegaconf import OmegaConf

from cocktail.config import Box, SystemConfig
from cocktail.systems.plant import Plant
from cocktail.verify.sets import Target


def b1(s, u):
    x0, x1 = s.unbind(-1)
    return torch.stack((x1, u[..., 0] * x1**2 - x0), dim=-1)


def b2(s, u):
    x0, x1 = s.unbind(-1)
    return torch.stack((x1 - x0**3, u[..., 0]), dim=-1)


def b3(s, u):
    x0, x1 = s.unbind(-1)
    g = (x0 + x1) ** 2 + 0.1
    return torch.stack((-x0 * g, (u[..., 0] + x0) * g), dim=-1)


def b4(s, u):
    x0, x1, x2 = s.unbind(-1)
    return torch.stack((-x0 + x1 - x2, -x0 * (x2 + 1) - x1, -x0 + u[..., 0]), dim=-1)


def b5(s, u):
    x0, x1, x2 = s.unbind(-1)
    return torch.stack((x2**3 - x1, x2, u[..., 0]), dim=-1)


def b6(s, u):
    x0, x1, x2, x3 = s.unbind(-1)
    return torch.stack((x1, -x0 + 0.1 * torch.sin(x2), x3, u[..., 0]), dim=-1)


@dataclass(frozen=True)
class Benchmark:
    """One benchmark as POLAR states it: from the box ``init``, after ``steps`` control periods of ``tau`` (u held),
    is every state inside the target box on (x0, x1)? (The other states are free; there is no unsafe set.)"""

    number: int
    tau: float
    steps: int
    init_low: tuple[float, ...]
    init_high: tuple[float, ...]
    target_low: tuple[float, float]
    target_high: tuple[float, float]
    substeps: int = 4  # flow-enclosure substeps per period (order 2: its error is third order in tau / substeps)

    def plant(self, substeps: int | None = None) -> Plant:
        """As a continuous-time plant: no disturbance, no control bound, and an X wide enough never to bind."""
        n = len(self.init_low)
        cfg = OmegaConf.structured(SystemConfig(
            name=f"reachnn_b{self.number}", ode=f"cocktail.verify.reachnn.b{self.number}",
            substeps=substeps or self.substeps, state_names=[f"x{i}" for i in range(n)], tau=self.tau,
            horizon=self.steps, safe=Box([-1e3] * n, [1e3] * n), init=Box(list(self.init_low), list(self.init_high)),
            control=Box([-1e6], [1e6]), disturbance=[0.0] * n))
        return Plant(cfg)

    def target(self) -> Target:
        free = [math.inf] * (len(self.init_low) - 2)
        return Target(torch.tensor([*self.target_low, *(-f for f in free)], dtype=torch.float64),
                      torch.tensor([*self.target_high, *free], dtype=torch.float64), when="final")


# the initial sets, periods, steps and targets of POLAR's examples/benchmark<N>/reachnn_benchmark_<N>.cpp
BENCHMARKS = [
    Benchmark(1, 0.2, 35, (0.8, 0.5), (0.9, 0.6), (0.0, 0.05), (0.2, 0.3)),
    Benchmark(2, 0.2, 10, (0.7, 0.7), (0.9, 0.9), (-0.3, -0.35), (0.1, 0.5)),
    Benchmark(3, 0.1, 60, (0.8, 0.4), (0.9, 0.5), (0.2, -0.3), (0.3, -0.05)),
    Benchmark(4, 0.1, 10, (0.25, 0.08, 0.25), (0.27, 0.10, 0.27), (-0.2, 0.0), (-0.1, 0.05)),
    Benchmark(5, 0.2, 10, (0.38, 0.45, 0.25), (0.40, 0.47, 0.27), (-0.43, 0.05), (-0.15, 0.22)),
    Benchmark(6, 0.5, 10, (-0.77, -0.45, 0.51, -0.30), (-0.75, -0.43, 0.53, -0.28), (-0.1, -0.9), (0.2, -0.6)),
]
