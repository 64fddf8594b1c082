"""Cartpole exactly as printed in the paper (Section IV); explicit Euler.

Note the printed equations differ from Gym's: the pole-inertia term is
``l * (1.333 - m_p cos^2)`` (no division by m_t) and the cart acceleration is
divided by m_t as a whole. We implement them as printed (docs/design.md).
"""

import torch


def dynamics(s: torch.Tensor, u: torch.Tensor, tau: float, m_p: float, m_t: float, g: float, l: float) -> torch.Tensor:
    x, x_dot, theta, theta_dot = s.unbind(-1)
    u = u[..., 0]
    sin, cos = torch.sin(theta), torch.cos(theta)
    psi = (u + m_p * l * theta_dot**2 * sin) / m_t
    theta_acc = (g * sin - cos * psi) * m_t / (l * (1.333 - m_p * cos**2))
    x_acc = (psi - m_p * l * cos * theta_acc) / m_t
    return torch.stack(
        (x + tau * x_dot, x_dot + tau * x_acc, theta + tau * theta_dot, theta_dot + tau * theta_acc), dim=-1
    )
