"""The evaluation stage: every method, clean and under every attack, on one fixed set of initial states."""

from __future__ import annotations

import logging
import time
from pathlib import Path

from omegaconf import DictConfig
from torch import nn
from tqdm import tqdm

from cocktail.attacks import AttackedController, make_attack
from cocktail.evaluation import (
    closed_loop_metrics,
    evaluation_states,
    sampled_lipschitz_lower_bound,
    controller_spectral_product,
)
from cocktail.experts import build_experts
from cocktail.io import save_json, save_torch
from cocktail.machine import machine
from cocktail.mixing import MixedController
from cocktail.nets import MLPController
from cocktail.ppo import load_policy
from cocktail.systems import ControlSystem

log = logging.getLogger(__name__)
# (method name in results.json, file under the run dir)
LEARNED = [("A_S", "switch/best.pt"), ("A_W", "mix/best.pt"), ("kappa_D", "distill/kappa_D.pt"),
           ("kappa_star", "distill/kappa_star.pt")]


def load_methods(cfg: DictConfig, run_dir: Path) -> dict[str, nn.Module]:
    """Each expert alone, then A_S, A_W, kappa_D, kappa* where their stage has run."""
    experts = build_experts(cfg, run_dir)
    plant = ControlSystem(cfg.system, batch_size=1, reward=cfg.reward)
    methods: dict[str, nn.Module] = {f"expert:{name}": e for name, e in experts.items()}
    for name, rel in LEARNED:
        path = run_dir / rel
        if not path.is_file():
            log.warning("evaluate: %s not found (%s); skipped", name, path)
            continue
        methods[name] = load_policy(path, experts, plant) if name in ("A_S", "A_W") else MLPController.load(path)
    return methods


def attack_settings(cfg: DictConfig) -> list[tuple[str, DictConfig, float]]:
    return [(f"{name}@{eps:g}", a, float(eps)) for name, a in cfg.attack.items() for eps in a.eps]


def evaluate_all(cfg: DictConfig, run_dir: Path, logger=None, progress: bool = True) -> dict:
    """Write ``results.json``: per method S_r (with 95% interval) and e, clean and per attack, and L."""
    start = time.perf_counter()
    plant = ControlSystem(cfg.system, batch_size=cfg.eval.num_initial_states, reward=cfg.reward)
    states = evaluation_states(plant, cfg)
    save_torch({"kind": "cocktail.evaluation_states", "states": states, "eval": dict(cfg.eval)},
               run_dir / "evaluation_states.pt")
    methods = load_methods(cfg, run_dir)
    settings = attack_settings(cfg)
    results = {}
    bar = tqdm(total=len(methods) * (1 + len(settings)), desc="evaluate", disable=not progress, leave=False)
    for name, controller in methods.items():
        entry = {"clean": closed_loop_metrics(controller, cfg, states, seed=cfg.seed)}
        bar.update()
        for label, attack_cfg, eps in settings:
            attack = make_attack(attack_cfg, eps, plant, seed=cfg.seed)
            entry[label] = closed_loop_metrics(AttackedController(controller, attack), cfg, states, seed=cfg.seed)
            bar.update()
        single = not isinstance(controller, MixedController)
        entry["lipschitz"] = {
            "spectral_product": controller_spectral_product(controller) if single else None,
            "sampled_lower": sampled_lipschitz_lower_bound(controller, plant.init_low, plant.init_high)
            if single else None,
        }
        results[name] = entry
        if logger is not None:
            for label, m in entry.items():
                if label != "lipschitz":
                    logger.log_scalar(f"evaluate/{name}/{label}/safe_rate", m["safe_rate"], step=0)
    bar.close()
    out = {
        "system": cfg.system.name,
        "seed": int(cfg.seed),
        "eval": {"num_initial_states": int(cfg.eval.num_initial_states), "seed": int(cfg.eval.seed)},
        "attacks": [label for label, _, _ in settings],
        "methods": results,
        "wall_time_s": time.perf_counter() - start,
        "machine": machine(),
    }
    save_json(out, run_dir / "results.json")
    return out
