"""The 3D system as the authors' release steps it (their ``3d_ppo/env_test.py``), on which the paper's 3D rows were
produced: not the forward-Euler map of the printed ODE (``cocktail.systems.threed``).

    x' = 0.5 z t^2 + u t^3 / 6 + 0.5 (z^2 t + z u t^2 + u^2 t^3 / 3)
    y' = y + t z + u t^2 / 2
    z' = z + t u

The release's first equation has no ``x + t y`` term: x is reset each step to the increment of the exact flow of
x' = y + z^2 / 2 under constant u, without the contributions of x and y (docs/design.md).
"""

import torch


def dynamics(s: torch.Tensor, u: torch.Tensor, tau: float) -> torch.Tensor:
    _, y, z = s.unbind(-1)
    u = u[..., 0]
    t = tau
    x_next = 0.5 * z * t**2 + u * t**3 / 6 + 0.5 * (z**2 * t + z * u * t**2 + u**2 * t**3 / 3)
    return torch.stack((x_next, y + t * z + u * t**2 / 2, z + t * u), dim=-1)
