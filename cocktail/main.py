"""Entry point: ``python -m cocktail.main system=S [stage=...]``."""

from __future__ import annotations

import logging

import hydra
import torch
from omegaconf import DictConfig

from cocktail.config import register, validate
from cocktail.rollout import simulate, summarize, trajectory_metrics
from cocktail.systems import ControlSystem, sample_box

log = logging.getLogger("cocktail")
register()


def evaluation_states(env: ControlSystem, cfg: DictConfig) -> torch.Tensor:
    """The fixed evaluation set: ``eval.num_initial_states`` points of X0, seeded by ``eval.seed``."""
    g = torch.Generator().manual_seed(cfg.eval.seed)
    return sample_box(env.init_low, env.init_high, cfg.eval.num_initial_states, g)


def run(cfg: DictConfig) -> dict:
    validate(cfg)
    torch.set_num_threads(cfg.num_threads)
    torch.manual_seed(cfg.seed)
    env = ControlSystem(cfg.system, batch_size=cfg.eval.num_initial_states, reward=cfg.reward, seed=cfg.seed)
    states = evaluation_states(env, cfg)
    zero = lambda td: td.set("action", torch.zeros(*env.batch_size, env.control_dim))  # noqa: E731
    summary = summarize(trajectory_metrics(simulate(env, zero, states)))
    log.info(
        "%s: zero controller on %d initial states: safe rate %.3f, energy %.2f",
        cfg.system.name, len(states), summary["safe_rate"], summary["energy"],
    )
    return summary


@hydra.main(version_base="1.3", config_path="../conf", config_name="config")
def main(cfg: DictConfig) -> None:
    run(cfg)


if __name__ == "__main__":
    main()
