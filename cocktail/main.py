"""Entry point: ``python -m cocktail.main system=S [stage=...]``.

``stage=all`` runs plant -> (experts, if ``experts.retrain``) -> mix -> switch -> distill -> evaluate -> verify
-> report.
Each stage reads what earlier stages wrote into the run dir and writes its own artefacts there; a finished stage
leaves ``stages/<stage>.json``, so re-running ``stage=all`` into the same run dir (``hydra.run.dir=...``) skips it.
A stage named explicitly (``stage=mix``) always runs.
"""

from __future__ import annotations

import logging
import shutil
from dataclasses import asdict
from pathlib import Path

import hydra
import torch
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf
from torchrl.record.loggers import TensorboardLogger

from cocktail.config import ZOO, Stage, register, validate
from cocktail.distill import collect_teacher_data, load_buffer, save_buffer, train_student
from cocktail.evaluate import evaluate_all, load_methods
from cocktail.evaluation import evaluate_controller
from cocktail.experts import build_experts
from cocktail.experts.ddpg import save_expert, train_card, train_ddpg
from cocktail.export import export_controller
from cocktail.io import ArtefactError, load_json, save_json
from cocktail.machine import machine
from cocktail.nets import MLPController
from cocktail.ppo import load_policy, train_policy
from cocktail.report import markdown, write_report
from cocktail.systems import ControlSystem
from cocktail.verify import verify_controllers

log = logging.getLogger("cocktail")
register()


def _plant(cfg: DictConfig, batch: int = 1) -> ControlSystem:
    return ControlSystem(cfg.system, batch_size=batch, reward=cfg.reward, seed=cfg.seed)


def _fmt(metrics: dict) -> str:
    return ", ".join(f"{k} {v:.3f}" for k, v in metrics.items() if isinstance(v, float))


def stage_plant(cfg: DictConfig, run_dir: Path, logger, resume: bool = False) -> dict:
    """Build the plant and roll out the zero controller: a smoke check of a (new) plant."""
    m = len(cfg.system.control.low)
    summary = evaluate_controller(lambda s: torch.zeros(s.shape[0], m), cfg, seed=cfg.seed)
    log.info("%s: zero controller on %d initial states: %s", cfg.system.name, cfg.eval.num_initial_states,
             _fmt(summary))
    return summary


def stage_experts(cfg: DictConfig, run_dir: Path, logger, resume: bool = False) -> dict:
    """Train every selected expert that has a ``train`` section (DDPG) into ``run_dir/experts``."""
    results = {}
    for name, expert in cfg.expert.items():
        if expert.train is None:
            continue
        card_path = run_dir / "experts" / f"{name}.json"
        if resume and card_path.is_file():  # trained before the run was interrupted
            MLPController.load(run_dir / "experts" / f"{name}.pt")  # refuses a corrupt checkpoint, naming it
            results[name] = load_json(card_path)["evaluation"]
            log.info("expert %s: reused from %s", name, card_path.parent)
            continue
        checkpoint = run_dir / "experts" / f".{name}.checkpoint"
        if not resume:
            shutil.rmtree(checkpoint, ignore_errors=True)
        actor, stats = train_ddpg(name, cfg, expert.train, logger, checkpoint=checkpoint)
        metrics = evaluate_controller(actor, cfg)
        card = train_card(name, cfg, expert.train, metrics, stats, actor)
        save_expert(actor, card, run_dir / "experts")
        if cfg.experts.install:
            save_expert(actor, card, ZOO / cfg.system.name)
            log.info("installed %s into the zoo at %s", name, ZOO / cfg.system.name)
        log.info("expert %s: %s (%.0f s)", name, _fmt(metrics), stats["wall_time_s"])
        results[name] = metrics
    return results


def stage_mix(cfg: DictConfig, run_dir: Path, logger, resume: bool = False, mode: str = "weights") -> dict:
    """Learn A_W (``mode="weights"``) or A_S (``mode="switch"``) with PPO into ``run_dir/mix`` or ``run_dir/switch``."""
    key = "mix" if mode == "weights" else "switch"
    experts = build_experts(cfg, run_dir)
    _, stats = train_policy(cfg, experts, mode, cfg[key], run_dir / key, logger, resume=resume)
    save_json({"method": "A_W" if mode == "weights" else "A_S", "experts": list(experts), **stats,
               "machine": machine()}, run_dir / key / "card.json")
    log.info("%s: best on evaluation %s (%.0f s)", key, _fmt(stats["best"]), stats["wall_time_s"])
    return {**stats["best"], "wall_time_s": stats["wall_time_s"]}


def stage_switch(cfg: DictConfig, run_dir: Path, logger, resume: bool = False) -> dict:
    if len(cfg.expert) < 2:
        log.info("switch: A_S needs at least two experts to choose from; skipped")
        return {"skipped": "fewer than two experts"}
    return stage_mix(cfg, run_dir, logger, resume, mode="switch")


def stage_distill(cfg: DictConfig, run_dir: Path, logger, resume: bool = False) -> dict:
    """Distil A_W into kappa_D (direct) and kappa* (``distill.robust``) from a saved replay buffer."""
    path = run_dir / "mix" / "best.pt"
    if not path.is_file():
        raise ArtefactError(f"the teacher A_W was not found at {path}: run stage=mix into this run dir first")
    teacher = load_policy(path, build_experts(cfg, run_dir), _plant(cfg))
    out = run_dir / "distill"
    buffer_path = out / "buffer"
    if buffer_path.exists():
        buffer = load_buffer(buffer_path, cfg.distill.batch_size)
        log.info("distill: reusing %d teacher pairs from %s", len(buffer), buffer_path)
    else:
        buffer = collect_teacher_data(teacher, cfg)
        save_buffer(buffer, buffer_path)
    results = {}
    for method, loss in (("kappa_D", "direct"), ("kappa_star", cfg.distill.robust)):
        if resume and (out / f"{method}.json").is_file():  # finished before the run was interrupted
            MLPController.load(out / f"{method}.pt")  # refuses a corrupt checkpoint, naming it
            results[method] = load_json(out / f"{method}.json")["evaluation"]
            log.info("%s: reused from %s", method, out)
            continue
        student, stats = train_student(buffer, cfg, loss, method, logger)
        metrics = evaluate_controller(student, cfg)
        card = {"method": method, "system": cfg.system.name, "seed": int(cfg.seed),
                "architecture": asdict(student.spec), "distill": OmegaConf.to_container(cfg.distill, resolve=True),
                "training": stats, "evaluation": metrics, "machine": machine()}
        student.save(out / f"{method}.pt", card=card)
        save_json(card, out / f"{method}.json")
        log.info("%s: %s (%.0f s)", method, _fmt(metrics), stats["wall_time_s"])
        results[method] = {**metrics, "wall_time_s": stats["wall_time_s"]}
    return results


def stage_evaluate(cfg: DictConfig, run_dir: Path, logger, resume: bool = False) -> dict:
    """Every method, clean and under every attack, into ``results.json``; every controller exported."""
    out = evaluate_all(cfg, run_dir, logger)
    plant = _plant(cfg)
    for name, controller in load_methods(cfg, run_dir).items():
        export_controller(name.replace(":", "_"), controller, cfg, plant, run_dir)
    log.info("evaluate: %d methods x %d settings in %.0f s", len(out["methods"]), 1 + len(out["attacks"]),
             out["wall_time_s"])
    return {"wall_time_s": out["wall_time_s"]}


def stage_verify(cfg: DictConfig, run_dir: Path, logger, resume: bool = False) -> dict:
    """The selected verifiers (``verifier=...``) on the students, into ``verification.json``."""
    if not cfg.verifier.kinds:
        log.info("verify: no verifier selected (verifier=none)")
        return {}
    out = verify_controllers(cfg, run_dir)
    return {name: {k: v.get("time_s") for k, v in r.items()} for name, r in out["controllers"].items()}


def stage_report(cfg: DictConfig, run_dir: Path, logger, resume: bool = False) -> dict:
    path = write_report(cfg, run_dir, load_methods(cfg, run_dir), logger)
    log.info("report: %s", path)
    return {"report": str(path)}


STAGES = {
    Stage.plant: stage_plant,
    Stage.experts: stage_experts,
    Stage.mix: stage_mix,
    Stage.switch: stage_switch,
    Stage.distill: stage_distill,
    Stage.evaluate: stage_evaluate,
    Stage.verify: stage_verify,
    Stage.report: stage_report,
}


def pipeline(cfg: DictConfig) -> list[Stage]:
    stages = [Stage.plant] + ([Stage.experts] if cfg.experts.retrain else [])
    return stages + [Stage.mix, Stage.switch, Stage.distill, Stage.evaluate, Stage.verify, Stage.report]


def run(cfg: DictConfig, run_dir: Path) -> dict:
    """Run ``cfg.stage`` (or the whole pipeline) into ``run_dir``; returns each stage's summary."""
    validate(cfg)
    torch.set_num_threads(cfg.num_threads)
    torch.manual_seed(cfg.seed)
    run_dir.mkdir(parents=True, exist_ok=True)
    logger = TensorboardLogger(exp_name="tensorboard", log_dir=str(run_dir))
    requested = Stage(cfg.stage)
    stages = pipeline(cfg) if requested is Stage.all else [requested]
    out = {}
    for stage in stages:
        marker = run_dir / "stages" / f"{stage.value}.json"
        if requested is Stage.all and marker.is_file():
            out[stage.value] = load_json(marker)
            log.info("%s: finished in an earlier run, reused (%s)", stage.value, marker)
            continue
        # inside stage=all a stage resumes its own partial work (checkpoints); a stage named explicitly starts afresh
        out[stage.value] = STAGES[stage](cfg, run_dir, logger, resume=requested is Stage.all)
        save_json(out[stage.value], marker)
    if (run_dir / "results.json").is_file() and Stage.evaluate.value in out:
        print(markdown(load_json(run_dir / "results.json")).split("\n## Safe rate")[0])
    return out


@hydra.main(version_base="1.3", config_path="../conf", config_name="config")
def main(cfg: DictConfig) -> None:
    run(cfg, Path(HydraConfig.get().runtime.output_dir))


if __name__ == "__main__":
    main()
