"""Gymnasium environments as plants: a batched, stateless step through the env's own physics.

Cocktail's plants are stateless (the state travels in the tensordict, so every evaluation, attack and validation
runs from given states with common random numbers). A Gymnasium env keeps its state inside; :class:`GymStep` makes it
stateless by setting each row's state, stepping the env, and reading the state back. That is why it is not TorchRL's
``GymEnv``, which keeps the env's state and resets it on termination: the independent re-simulation
(``benchmarks/resimulate_gym.py``) uses ``GymEnv`` itself, so the two paths check each other.

How the state is read and set (``system.gym.state``, detected when left out):

* ``hook``: the env defines ``state_vector() -> array [n]`` and ``set_state_vector(s)`` (the one hook a user's env
  adds; docs/user_env.md);
* ``mujoco``: a ``MujocoEnv``: the state is ``(qpos, qvel)``, set with ``set_state``; stepped for the whole batch at
  once by ``mujoco.rollout`` with the env's own model and frame skip, once checked to agree with the env's ``step``;
* ``classic``: classic control: ``unwrapped.state``.

An env with none of these, a discrete action space, or an observation that is not its state without a
``system.observation`` map is refused with the reason (:func:`check_gym_plant`).

Example:
    >>> import torch
    >>> from omegaconf import OmegaConf
    >>> step = GymStep(OmegaConf.create({"id": "Pendulum-v1", "kwargs": {}, "state": None}))
    >>> step(torch.zeros(3, 2), torch.ones(3, 1)).shape
    torch.Size([3, 2])
"""

from __future__ import annotations

import functools
import importlib
import json
import os

import numpy as np
import torch
from omegaconf import OmegaConf

from cocktail.config import ConfigError, require

ACCESS = ("hook", "mujoco", "classic")


def _gymnasium():
    try:
        import gymnasium
    except ImportError as e:
        raise ConfigError("system.gym: Gymnasium plants need the gym extra: pip install -e '.[gym]'") from e
    return gymnasium


def make_env(gym):
    """The env of ``system.gym`` (its ``id``: a registered id or ``package.module:Class``), reset once; refused in
    one line naming ``system.gym.id`` if it cannot be made."""
    gymnasium = _gymnasium()

    if ":" in gym.id:
        module, _, name = gym.id.partition(":")
        try:
            cls = getattr(importlib.import_module(module), name)
        except (ImportError, AttributeError) as e:
            raise ConfigError(f"system.gym.id: cannot import {gym.id!r}: {type(e).__name__}: {e}") from e
        require(isinstance(cls, type) and issubclass(cls, gymnasium.Env), "system.gym.id",
                f"{gym.id!r} is not a gymnasium.Env class")
        make = lambda: cls(**dict(gym.kwargs))  # noqa: E731
    else:
        make = lambda: gymnasium.make(gym.id, **dict(gym.kwargs))  # noqa: E731
    try:
        env = make()
    except gymnasium.error.Error as e:  # an unregistered id, a missing dependency (mujoco), a wrong version
        raise ConfigError(f"system.gym.id: {gym.id!r}: {type(e).__name__}: {e}") from e
    except TypeError as e:  # kwargs the env does not take
        raise ConfigError(f"system.gym.kwargs: {gym.id!r} refuses {dict(gym.kwargs)}: {e}") from e
    env.reset(seed=0)
    return env


def state_access(env, requested: str | None) -> str:
    """Which of :data:`ACCESS` reads and sets this env's state (the requested one, checked; else detected)."""
    base = env.unwrapped
    able = {"hook": hasattr(base, "set_state_vector") and hasattr(base, "state_vector"),
            "mujoco": hasattr(base, "set_state") and hasattr(base, "data") and hasattr(base.data, "qpos"),
            "classic": getattr(base, "state", None) is not None}
    if requested is not None:
        require(requested in ACCESS, "system.gym.state", f"unknown {requested!r}; choose one of {list(ACCESS)}")
        require(able[requested], "system.gym.state", f"{type(base).__name__} cannot be set to a state as {requested!r}")
        return requested
    for name in ACCESS:
        if able[name]:
            return name
    raise ConfigError(f"system.gym: {type(base).__name__} cannot be set to a state: it defines no "
                      "state_vector() / set_state_vector(s) (docs/user_env.md), is not a MujocoEnv, and has no "
                      "classic-control `state`; Cocktail evaluates from fixed states, so it needs one of them")


def get_state(base, access: str) -> np.ndarray:
    if access == "hook":
        return np.asarray(base.state_vector(), dtype=np.float64)
    if access == "mujoco":
        return np.concatenate([base.data.qpos, base.data.qvel]).astype(np.float64)
    return np.asarray(base.state, dtype=np.float64)


def set_state(base, access: str, s: np.ndarray) -> None:
    if access == "hook":
        base.set_state_vector(s)
    elif access == "mujoco":
        nq = base.model.nq
        base.set_state(s[:nq], s[nq:])
    else:
        base.state = np.array(s, dtype=np.float64)


class GymStep:
    """``s' = env.step(u) from s`` for a batch ``[B, n]`` of states and ``[B, m]`` of controls (a torch function,
    like every plant's ``dynamics``; no gradients). ``B`` rows, one env: each row sets the state and steps, except for
    MuJoCo envs, which ``mujoco.rollout`` steps all at once (:meth:`use_rollout` checks it agrees first)."""

    def __init__(self, gym):
        self.env = make_env(gym)
        self.base = self.env.unwrapped
        self.access = state_access(self.env, gym.state)
        self.state_dim = len(get_state(self.base, self.access))
        self.rollout = None

    def env_step(self, s: np.ndarray, u: np.ndarray):
        """One step of the env itself from state ``s``: ``(next state, the env's observation)``."""
        set_state(self.base, self.access, s)
        obs, *_ = self.base.step(u)  # float64, as mujoco.rollout applies it
        return get_state(self.base, self.access), np.asarray(obs, dtype=np.float64)

    def use_rollout(self, states: np.ndarray, controls: np.ndarray, tol: float = 1e-8) -> bool:
        """Step MuJoCo envs with ``mujoco.rollout`` from now on if it gives the env's own ``step`` on these samples to
        ``tol``; an env whose ``step`` does more than ``do_simulation`` keeps the row-by-row path."""
        if self.access != "mujoco":
            return False
        import mujoco
        from mujoco import rollout

        model, spec = self.base.model, mujoco.mjtState.mjSTATE_FULLPHYSICS
        template = np.empty(mujoco.mj_stateSize(model, spec))
        mujoco.mj_getState(model, self.base.data, template, spec)
        # one MjData per thread: mujoco.rollout splits the batch over them (its C threads, not Python's)
        threads = min(2, os.cpu_count() or 1)
        self.rollout = (rollout.Rollout(nthread=threads), model, [mujoco.MjData(model) for _ in range(threads)],
                        template)
        got = self._rollout_step(states, controls)
        want = np.stack([self.env_step(s, u)[0] for s, u in zip(states, controls, strict=True)])
        if not np.allclose(got, want, rtol=0, atol=tol):
            self.rollout = None
        return self.rollout is not None

    def _rollout_step(self, s: np.ndarray, u: np.ndarray) -> np.ndarray:
        rollout, model, data, template = self.rollout
        nq, nv = model.nq, model.nv
        initial = np.repeat(template[None], len(s), 0)
        initial[:, 0] = 0.0  # time
        initial[:, 1:1 + nq + nv] = s  # FULLPHYSICS starts: time, qpos, qvel
        control = np.repeat(u[:, None, :], self.base.frame_skip, 1)
        state, _ = rollout.rollout(model, data, initial, control)
        return state[:, -1, 1:1 + nq + nv]

    def __call__(self, state: torch.Tensor, u: torch.Tensor, tau: float | None = None, **params) -> torch.Tensor:
        s = state.detach().cpu().double().numpy()
        a = u.detach().cpu().double().numpy()
        if self.rollout is not None:
            nxt = self._rollout_step(s, a)
        else:
            nxt = np.stack([self.env_step(si, ai)[0] for si, ai in zip(s, a, strict=True)]) if len(s) else s
        return torch.from_numpy(nxt).to(state.dtype)


def check_gym_plant(system, observe) -> GymStep:
    """The env of ``system.gym`` steps from states, has a continuous action space of U's size, a state of
    ``state_names``' size, and an observation that is its state or ``observe(state)``: else one line naming the
    key. Returns the checked step."""
    gymnasium = _gymnasium()

    step = GymStep(system.gym)
    space, name = step.env.action_space, system.gym.id
    require(isinstance(space, gymnasium.spaces.Box), "system.gym.id",
            f"{name} has a {type(space).__name__} action space; Cocktail mixes continuous controls (a Box)")
    m, n = len(system.control.low), len(system.state_names)
    require(space.shape == (m,), "system.control", f"{name}'s actions have shape {space.shape}, U has {m} values")
    require(step.state_dim == n, "system.state_names",
            f"{name}'s state ({step.access}) has {step.state_dim} values, state_names has {n}")
    dt = getattr(step.base, "dt", None)  # MuJoCo and classic-control envs say how long one step is
    require(dt is None or abs(float(dt) - float(system.tau)) < 1e-9, "system.tau",
            f"{name} steps {dt} s at a time, system.tau says {system.tau}")
    states, controls = samples(system, 4)
    nxt, obs = zip(*(step.env_step(s, u) for s, u in zip(states, controls, strict=True)), strict=True)
    nxt, obs = np.stack(nxt), np.stack(obs)
    mapped = observe(torch.from_numpy(nxt)).double().numpy() if observe is not None else nxt
    if observe is None:
        require(obs.shape == nxt.shape and np.allclose(obs, nxt, atol=1e-5), "system.observation",
                f"{name}'s observation ({obs.shape[1]} values) is not its state ({n} values, {step.access}); give "
                "system.observation, a torch function from states [B, n] to observations")
    else:
        require(mapped.shape == obs.shape and np.allclose(mapped, obs, atol=1e-4), "system.observation",
                f"{system.observation} disagrees with {name}'s own observation "
                f"(shape {mapped.shape[1:]} vs {obs.shape[1:]}"
                + (f", max error {np.abs(mapped - obs).max():.3g})" if mapped.shape == obs.shape else ")"))
    return step


def samples(system, k: int = 64) -> tuple[np.ndarray, np.ndarray]:
    """``k`` states of X0 and controls of U (seeded): where a fast path is checked against the env's own step."""
    g = np.random.default_rng(0)
    lo, hi = np.asarray(system.init.low, dtype=np.float64), np.asarray(system.init.high, dtype=np.float64)
    u_lo, u_hi = np.asarray(system.control.low, dtype=np.float64), np.asarray(system.control.high, dtype=np.float64)
    return lo + (hi - lo) * g.random((k, len(lo))), u_lo + (u_hi - u_lo) * g.random((k, len(u_lo)))


@functools.cache
def _shared_step(key: str) -> GymStep:
    system = OmegaConf.create(json.loads(key))
    step = GymStep(system.gym)
    step.use_rollout(*samples(system))
    return step


def gym_step(system) -> GymStep:
    """The step of ``system.gym``, one per process and env config: it is stateless, so every plant of a run shares
    one env (making a MuJoCo env and checking its fast path costs more than a batch of steps)."""
    fields = {"gym": system.gym, "init": system.init, "control": system.control}
    return _shared_step(json.dumps(OmegaConf.to_container(OmegaConf.create(fields), resolve=True), sort_keys=True))
