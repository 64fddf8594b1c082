"""A user's own plant: a damped inverted pendulum, as an explicit Euler step (dynamics) and as an ODE (rhs).

theta'' = g/l sin(theta) - b theta' + u / (m l^2)
"""

import torch


def dynamics(s: torch.Tensor, u: torch.Tensor, tau: float, g: float, l: float, m: float, b: float) -> torch.Tensor:
    theta, omega = s.unbind(-1)
    alpha = g / l * torch.sin(theta) - b * omega + u[..., 0] / (m * l**2)
    return torch.stack((theta + tau * omega, omega + tau * alpha), dim=-1)


def rhs(s: torch.Tensor, u: torch.Tensor, g: float, l: float, m: float, b: float) -> torch.Tensor:
    """The same pendulum in continuous time, d(theta, omega)/dt (conf/system/pendulum_ode.yaml)."""
    theta, omega = s.unbind(-1)
    return torch.stack((omega, g / l * torch.sin(theta) - b * omega + u[..., 0] / (m * l**2)), dim=-1)
