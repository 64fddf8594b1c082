"""Closed-loop rollouts from a fixed set of initial states, and their metrics."""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from cocktail.keys import KEYS


def simulate(env: EnvBase, policy, initial_states: torch.Tensor, steps: int | None = None) -> TensorDictBase:
    """Roll ``policy`` out for the plant's horizon from ``initial_states``; returns ``[B, T]`` data.

    Trajectories that leave X run on (an evaluation plant, ``terminate=False``) or are reset by the rollout;
    either way :func:`trajectory_metrics` masks everything after a trajectory's first unsafe or ``done`` step.
    """
    base = env.base_env if hasattr(env, "base_env") else env
    steps = base.horizon if steps is None else steps
    td = env.reset(TensorDict({KEYS.state: initial_states}, batch_size=env.batch_size), set_state=True)
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        return env.rollout(steps, policy, tensordict=td, auto_reset=False, break_when_any_done=False)


def alive_mask(traj: TensorDictBase) -> torch.Tensor:
    """``[B, T]``: True up to and including each trajectory's first unsafe or ``done`` step (later steps run on
    outside X, or belong to a reset)."""
    ended = traj["next", "done"][..., 0] | ~traj["next", KEYS.safe][..., 0]
    return torch.cumprod(torch.cat([torch.ones_like(ended[:, :1]), ~ended[:, :-1]], dim=1), dim=1).bool()


def trajectory_metrics(traj: TensorDictBase) -> dict[str, torch.Tensor]:
    """Per-trajectory ``safe`` (every state inside X for all T steps) and ``energy`` (sum_t |u(t)|_1).

    Energy is summed up to and including the first ``done``.
    """
    alive = alive_mask(traj)
    safe = (traj["next", KEYS.safe][..., 0] | ~alive).all(dim=1)
    energy = (traj["next", KEYS.u].abs().sum(-1) * alive).sum(dim=1)
    ret = (traj["next", "reward"][..., 0] * alive).sum(dim=1)
    return {"safe": safe, "energy": energy, "return": ret}


def summarize(metrics: dict[str, torch.Tensor]) -> dict[str, float]:
    """Safe rate S_r, energy e (mean over safe trajectories, NaN when none is safe) and mean return."""
    safe = metrics["safe"]
    energy = metrics["energy"][safe].mean().item() if safe.any() else float("nan")
    return {"safe_rate": safe.float().mean().item(), "energy": energy, "return": metrics["return"].mean().item()}
