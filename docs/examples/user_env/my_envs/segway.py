"""A Gymnasium env of your own: a two-wheeled robot balancing upright (a pendulum on a wheel), in plain numpy.

Nothing here knows Cocktail except the one hook it needs, ``state_vector()`` / ``set_state_vector(s)``: Cocktail
evaluates every controller from the same fixed initial states, so it must be able to put the env in a state.
"""

import gymnasium
import numpy as np


class Segway(gymnasium.Env):
    """State (theta, omega): tilt (rad) and its rate; action: the wheel torque in [-1, 1]; observation = state."""

    dt, gravity, gain, damping = 0.05, 12.0, 6.0, 0.3

    def __init__(self, tilt_limit: float = 0.6):
        self.tilt_limit = tilt_limit
        self.observation_space = gymnasium.spaces.Box(-np.inf, np.inf, (2,), np.float64)
        self.action_space = gymnasium.spaces.Box(-1.0, 1.0, (1,), np.float32)
        self.state = np.zeros(2)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.state = self.np_random.uniform(-0.1, 0.1, 2)
        return self.state.copy(), {}

    def step(self, action):
        theta, omega = self.state
        torque = float(np.clip(action[0], -1.0, 1.0))
        alpha = self.gravity * np.sin(theta) - self.damping * omega - self.gain * torque * np.cos(theta)
        omega = omega + self.dt * alpha
        self.state = np.array([theta + self.dt * omega, omega])
        fallen = abs(self.state[0]) > self.tilt_limit
        reward = 1.0 - self.state[0] ** 2 - 0.1 * torque**2
        return self.state.copy(), reward, bool(fallen), False, {}

    # the hook Cocktail reads and sets the state through
    def state_vector(self) -> np.ndarray:
        return self.state.copy()

    def set_state_vector(self, s) -> None:
        self.state = np.array(s, dtype=np.float64)
