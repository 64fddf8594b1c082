"""Gymnasium's MuJoCo InvertedDoublePendulum-v5 (``conf/system/inverted_double_pendulum.yaml``): its 9-D observation
of the 6-D state ``(x, theta1, theta2, x_dot, theta1_dot, theta2_dot)``."""

import torch


def observation(state: torch.Tensor) -> torch.Tensor:
    """``(x, sin theta1, sin theta2, cos theta1, cos theta2, clip(velocities, +-10), constraint force)``, what
    InvertedDoublePendulum-v5 observes. The constraint force is the cart's rail limit's: 0 inside X, which keeps
    the cart off the limit."""
    position, angles, velocities = state[..., :1], state[..., 1:3], state[..., 3:]
    return torch.cat([position, angles.sin(), angles.cos(), velocities.clamp(-10.0, 10.0),
                      torch.zeros_like(position)], -1)
