"""Van der Pol oscillator, the paper's Eq. (4) without the disturbance (the plant adds it)."""

import torch


def dynamics(s: torch.Tensor, u: torch.Tensor, tau: float) -> torch.Tensor:
    s1, s2 = s.unbind(-1)
    u = u[..., 0]
    return torch.stack((s1 + tau * s2, s2 + tau * ((1 - s1**2) * s2 - s1 + u)), dim=-1)
