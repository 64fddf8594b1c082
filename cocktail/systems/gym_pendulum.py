"""Gymnasium's Pendulum-v1 (``conf/system/gym_pendulum.yaml``): its observation of the state ``(theta, theta_dot)``."""

import torch


def observation(state: torch.Tensor) -> torch.Tensor:
    """``(cos theta, sin theta, theta_dot)``, what Pendulum-v1 observes (and its SB3 experts read)."""
    theta, theta_dot = state.unbind(-1)
    return torch.stack([theta.cos(), theta.sin(), theta_dot], -1)
