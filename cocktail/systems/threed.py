"""The 3D polynomial system (Sassi et al. 2017, example 15), forward Euler as printed:
x' = y + 0.5 z^2, y' = z, z' = u.

The authors' released code drops the ``x + tau * (.)`` of the first equation, so
the paper's 3D figures do not hold for these equations (see docs/design.md).
"""

import torch


def dynamics(s: torch.Tensor, u: torch.Tensor, tau: float) -> torch.Tensor:
    x, y, z = s.unbind(-1)
    u = u[..., 0]
    return torch.stack((x + tau * (y + 0.5 * z**2), y + tau * z, z + tau * u), dim=-1)
