"""Entry point: ``python -m cocktail.main system=S [stage=...]``.

Each stage reads what earlier stages wrote into the run dir and writes its own artefacts there.
"""

from __future__ import annotations

import logging
from pathlib import Path

import hydra
import torch
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig
from torchrl.record.loggers import TensorboardLogger

from cocktail.config import ZOO, Stage, register, validate
from cocktail.evaluation import as_policy, evaluate_controller, evaluation_states
from cocktail.experts import build_experts
from cocktail.experts.ddpg import save_expert, train_card, train_ddpg
from cocktail.io import save_json
from cocktail.machine import machine
from cocktail.ppo import train_policy
from cocktail.rollout import simulate, summarize, trajectory_metrics
from cocktail.systems import ControlSystem

log = logging.getLogger("cocktail")
register()


def stage_plant(cfg: DictConfig, run_dir: Path, logger) -> dict:
    """Build the plant and roll out the zero controller: a smoke check of a (new) plant."""
    env = ControlSystem(cfg.system, batch_size=cfg.eval.num_initial_states, reward=cfg.reward, seed=cfg.seed)
    zero = lambda s: torch.zeros(s.shape[0], env.control_dim)  # noqa: E731
    summary = summarize(trajectory_metrics(simulate(env, as_policy(zero), evaluation_states(env, cfg))))
    log.info(
        "%s: zero controller on %d initial states: safe rate %.3f, energy %.2f",
        cfg.system.name, cfg.eval.num_initial_states, summary["safe_rate"], summary["energy"],
    )
    return summary


def stage_experts(cfg: DictConfig, run_dir: Path, logger) -> dict:
    """Train every selected expert that has a ``train`` section (DDPG) into ``run_dir/experts``."""
    results = {}
    for name, expert in cfg.expert.items():
        if expert.train is None:
            continue
        actor, stats = train_ddpg(name, cfg, expert.train, logger)
        metrics = evaluate_controller(actor, cfg)
        card = train_card(name, cfg, expert.train, metrics, stats, actor)
        save_expert(actor, card, run_dir / "experts")
        if cfg.experts.install:
            save_expert(actor, card, ZOO / cfg.system.name)
            log.info("installed %s into the zoo at %s", name, ZOO / cfg.system.name)
        log.info("expert %s: %s (%.0f s)", name, _fmt(metrics), stats["wall_time_s"])
        results[name] = metrics
    return results


def stage_mix(cfg: DictConfig, run_dir: Path, logger, mode: str = "weights") -> dict:
    """Learn A_W (``mode="weights"``) or A_S (``mode="switch"``) with PPO into ``run_dir/mix`` or ``run_dir/switch``."""
    key = "mix" if mode == "weights" else "switch"
    experts = build_experts(cfg, run_dir)
    controller, stats = train_policy(cfg, experts, mode, cfg[key], run_dir / key, logger)
    save_json({"method": "A_W" if mode == "weights" else "A_S", "experts": list(experts), **stats,
               "machine": machine()}, run_dir / key / "card.json")
    log.info("%s: best on evaluation %s (%.0f s)", key, _fmt(stats["best"]), stats["wall_time_s"])
    return stats["best"]


def stage_switch(cfg: DictConfig, run_dir: Path, logger) -> dict:
    return stage_mix(cfg, run_dir, logger, mode="switch")


def stage_evaluate_experts(cfg: DictConfig, run_dir: Path, logger) -> dict:
    experts = build_experts(cfg, run_dir)
    results = {f"expert:{name}": evaluate_controller(e, cfg) for name, e in experts.items()}
    for name, m in results.items():
        log.info("%s: %s", name, _fmt(m))
    return results


def _fmt(metrics: dict) -> str:
    return ", ".join(f"{k} {v:.3f}" for k, v in metrics.items())


STAGES = {
    Stage.plant: stage_plant,
    Stage.experts: stage_experts,
    Stage.mix: stage_mix,
    Stage.switch: stage_switch,
}


def run(cfg: DictConfig, run_dir: Path) -> dict:
    validate(cfg)
    torch.set_num_threads(cfg.num_threads)
    torch.manual_seed(cfg.seed)
    run_dir.mkdir(parents=True, exist_ok=True)
    logger = TensorboardLogger(exp_name="tensorboard", log_dir=str(run_dir))
    stage = Stage(cfg.stage)
    if stage is Stage.all:
        out = {"plant": stage_plant(cfg, run_dir, logger)}
        if cfg.experts.retrain:
            out["experts"] = stage_experts(cfg, run_dir, logger)
        out["evaluate"] = stage_evaluate_experts(cfg, run_dir, logger)
        return out
    return {stage.value: STAGES[stage](cfg, run_dir, logger)}


@hydra.main(version_base="1.3", config_path="../conf", config_name="config")
def main(cfg: DictConfig) -> None:
    run(cfg, Path(HydraConfig.get().runtime.output_dir))


if __name__ == "__main__":
    main()
