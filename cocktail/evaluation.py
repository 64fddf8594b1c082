"""Evaluation of a controller on the fixed set of initial states: safe rate, energy, Lipschitz constant."""

from __future__ import annotations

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
    """Safe rate and energy of ``controller`` on the evaluation set (plant seeded by ``seed``)."""
    plant = ControlSystem(cfg.system, batch_size=cfg.eval.num_initial_states, reward=cfg.reward, seed=seed)
    states = evaluation_states(plant, cfg)
    metrics = summarize(trajectory_metrics(simulate(plant, as_policy(controller), states)))
    if hasattr(controller, "lipschitz_spectral_product"):
        metrics["lipschitz"] = controller.lipschitz_spectral_product()
    return metrics
