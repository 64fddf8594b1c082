"""Evaluation of a controller on the fixed set of initial states: safe rate, energy, Lipschitz constant."""

from __future__ import annotations

import math

import torch
from omegaconf import DictConfig
from tensordict.nn import TensorDictModule
from torch import nn

from cocktail.rollout import simulate, summarize, trajectory_metrics
from cocktail.systems import ControlSystem, sample_box


def evaluation_states(plant: ControlSystem, cfg: DictConfig) -> torch.Tensor:
    """The fixed evaluation set: ``eval.num_initial_states`` points of X0, seeded by ``eval.seed``.

    It depends only on the plant and ``eval``, never on the run seed, so every method and every seed is
    evaluated from the same initial states.
    """
    g = torch.Generator().manual_seed(cfg.eval.seed)
    return sample_box(plant.init_low, plant.init_high, cfg.eval.num_initial_states, g)


def as_policy(controller: nn.Module) -> TensorDictModule:
    """A state-feedback controller as a TorchRL policy: ``observation -> action``."""
    return TensorDictModule(controller, in_keys=["observation"], out_keys=["action"])


def evaluate_controller(controller: nn.Module, cfg: DictConfig, seed: int = 0) -> dict[str, float]:
    """:func:`closed_loop_metrics` on the fixed evaluation set, plus L for a single network."""
    plant = ControlSystem(cfg.system, batch_size=cfg.eval.num_initial_states, reward=cfg.reward)
    metrics = closed_loop_metrics(controller, cfg, evaluation_states(plant, cfg), seed=seed)
    if hasattr(controller, "lipschitz_spectral_product"):
        metrics["lipschitz"] = controller.lipschitz_spectral_product()
    return metrics


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95% Wilson score interval of a binomial proportion."""
    if n == 0:
        return (float("nan"), float("nan"))
    p = successes / n
    denom = 1 + z**2 / n
    centre = (p + z**2 / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z**2 / (4 * n**2)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


def closed_loop_metrics(controller: nn.Module, cfg: DictConfig, states: torch.Tensor, seed: int = 0) -> dict:
    """S_r with its Wilson interval and e (mean over safe trajectories of sum_t |u(t)|_1), on given states."""
    plant = ControlSystem(cfg.system, batch_size=len(states), reward=cfg.reward, seed=seed)
    per_traj = trajectory_metrics(simulate(plant, as_policy(controller), states))
    out = summarize(per_traj)
    low, high = wilson_interval(int(per_traj["safe"].sum()), len(states))
    out["safe_rate_ci95"] = [low, high]
    if cfg.system.energy_unit:
        out["energy_normalised"] = out["energy"] / cfg.system.energy_unit
    return out


def controller_spectral_product(controller: nn.Module) -> float | None:
    """The paper's L for a single network (product of spectral norms); exact for a linear controller."""
    if hasattr(controller, "lipschitz_spectral_product"):
        return controller.lipschitz_spectral_product()
    if hasattr(controller, "gain"):
        return torch.linalg.matrix_norm(controller.gain.double(), ord=2).item()
    return None


def sampled_lipschitz_lower_bound(controller: nn.Module, low: torch.Tensor, high: torch.Tensor,
                                  samples: int = 10_000, seed: int = 0) -> float | None:
    """max over samples of X0 of the spectral norm of the Jacobian du/ds: a lower bound on the Lipschitz constant."""
    if not getattr(controller, "differentiable", True):
        return None
    s = sample_box(low, high, samples, torch.Generator().manual_seed(seed)).to(low.dtype)
    jac = torch.func.vmap(torch.func.jacrev(lambda x: controller(x.unsqueeze(0)).squeeze(0)))(s)  # [N, m, n]
    return torch.linalg.matrix_norm(jac.detach(), ord=2).max().item()
