"""Entry point: ``python -m cocktail.main system=S [stage=...]``.

Each stage reads what earlier stages wrote into the run dir and writes its own artefacts there.
"""

from __future__ import annotations

import logging
from pathlib import Path

import hydra
import torch
from hydra.core.hydra_config import HydraConfig
from dataclasses import asdict

from omegaconf import DictConfig, OmegaConf
from torchrl.record.loggers import TensorboardLogger

from cocktail.config import ZOO, Stage, register, validate
from cocktail.evaluate import evaluate_all
from cocktail.evaluation import as_policy, evaluate_controller, evaluation_states
from cocktail.experts import build_experts
from cocktail.experts.ddpg import save_expert, train_card, train_ddpg
from cocktail.distill import collect_teacher_data, load_buffer, save_buffer, train_student
from cocktail.export import export_controller
from cocktail.io import ArtefactError, save_json
from cocktail.machine import machine
from cocktail.ppo import load_policy, train_policy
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
    plant = ControlSystem(cfg.system, batch_size=1, reward=cfg.reward)
    export_controller("A_W" if mode == "weights" else "A_S", controller, cfg, plant, run_dir)
    save_json({"method": "A_W" if mode == "weights" else "A_S", "experts": list(experts), **stats,
               "machine": machine()}, run_dir / key / "card.json")
    log.info("%s: best on evaluation %s (%.0f s)", key, _fmt(stats["best"]), stats["wall_time_s"])
    return stats["best"]


def stage_switch(cfg: DictConfig, run_dir: Path, logger) -> dict:
    return stage_mix(cfg, run_dir, logger, mode="switch")


def load_mixed(cfg: DictConfig, run_dir: Path, key: str = "mix"):
    """A_W (``key="mix"``) or A_S (``"switch"``) from its stage's checkpoint."""
    path = run_dir / key / "best.pt"
    if not path.is_file():
        raise ArtefactError(f"{key} policy not found at {path}: run stage={key} into this run dir first")
    plant = ControlSystem(cfg.system, batch_size=1, reward=cfg.reward)
    return load_policy(path, build_experts(cfg, run_dir), plant)


def stage_distill(cfg: DictConfig, run_dir: Path, logger) -> dict:
    """Distil A_W into kappa_D (direct) and kappa* (``distill.robust``) from a saved replay buffer."""
    teacher = load_mixed(cfg, run_dir, "mix")
    out = run_dir / "distill"
    buffer_path = out / "buffer"
    if buffer_path.exists():
        buffer = load_buffer(buffer_path, cfg.distill.batch_size)
        log.info("distill: reusing %d teacher pairs from %s", len(buffer), buffer_path)
    else:
        buffer = collect_teacher_data(teacher, cfg)
        save_buffer(buffer, buffer_path)
    plant = ControlSystem(cfg.system, batch_size=1, reward=cfg.reward)
    results = {}
    for method, loss in (("kappa_D", "direct"), ("kappa_star", cfg.distill.robust)):
        student, stats = train_student(buffer, cfg, loss, method, logger)
        metrics = evaluate_controller(student, cfg)
        card = {"method": method, "system": cfg.system.name, "seed": cfg.seed, "architecture": asdict(student.spec),
                "distill": OmegaConf.to_container(cfg.distill, resolve=True), "training": stats,
                "evaluation": metrics, "machine": machine()}
        student.save(out / f"{method}.pt", card=card)
        save_json(card, out / f"{method}.json")
        export_controller(method, student, cfg, plant, run_dir)
        log.info("%s: %s (%.0f s)", method, _fmt(metrics), stats["wall_time_s"])
        results[method] = metrics
    return results


def stage_evaluate_experts(cfg: DictConfig, run_dir: Path, logger) -> dict:
    experts = build_experts(cfg, run_dir)
    plant = ControlSystem(cfg.system, batch_size=1, reward=cfg.reward)
    results = {}
    for name, expert in experts.items():
        results[f"expert:{name}"] = evaluate_controller(expert, cfg)
        export_controller(f"expert_{name}", expert, cfg, plant, run_dir)
    for name, m in results.items():
        log.info("%s: %s", name, _fmt(m))
    return results


def stage_evaluate(cfg: DictConfig, run_dir: Path, logger) -> dict:
    """Every method, clean and under every attack, into ``results.json``."""
    out = evaluate_all(cfg, run_dir, logger)
    log.info("evaluate: %d methods x %d settings in %.0f s", len(out["methods"]), 1 + len(out["attacks"]),
             out["wall_time_s"])
    return out


def _fmt(metrics: dict) -> str:
    return ", ".join(f"{k} {v:.3f}" for k, v in metrics.items() if isinstance(v, float))


STAGES = {
    Stage.plant: stage_plant,
    Stage.experts: stage_experts,
    Stage.mix: stage_mix,
    Stage.switch: stage_switch,
    Stage.distill: stage_distill,
    Stage.evaluate: stage_evaluate,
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
        out["mix"] = stage_mix(cfg, run_dir, logger)
        out["switch"] = stage_switch(cfg, run_dir, logger)
        out["distill"] = stage_distill(cfg, run_dir, logger)
        out["evaluate"] = stage_evaluate(cfg, run_dir, logger)
        return out
    return {stage.value: STAGES[stage](cfg, run_dir, logger)}


@hydra.main(version_base="1.3", config_path="../conf", config_name="config")
def main(cfg: DictConfig) -> None:
    run(cfg, Path(HydraConfig.get().runtime.output_dir))


if __name__ == "__main__":
    main()
