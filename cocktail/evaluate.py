"""Every method, clean and under every attack, on one fixed set of initial states: the content of results.json."""

from __future__ import annotations

import time

import torch
from torch import nn
from tqdm import tqdm

from cocktail.attacks import AttackedController, make_attack
from cocktail.lipschitz import lipschitz_entry
from cocktail.machine import machine
from cocktail.metrics import Scorer


def attack_settings(attacks) -> list[tuple[str, object, float]]:
    """``(label, attack config, eps)`` for every attack of ``cfg.attack`` and every budget in its ``eps``."""
    return [(f"{name}@{eps:g}", a, float(eps)) for name, a in attacks.items() for eps in a.eps]


def evaluate_methods(methods: dict[str, nn.Module], scorer: Scorer, attacks, seed: int, logger=None,
                     progress: bool = True) -> dict:
    """Per method: S_r (with 95% interval) and e, clean and per attack setting, and L (both units)."""
    start = time.perf_counter()
    plant = scorer.plant
    settings = attack_settings(attacks)
    results = {}
    bar = tqdm(total=len(methods) * (1 + len(settings)), desc="evaluate", disable=not progress, leave=False)
    for name, controller in methods.items():
        entry = {"clean": scorer(controller)}
        bar.update()
        for label, attack_cfg, eps in settings:
            attack = make_attack(attack_cfg, eps, plant, seed=seed)
            entry[label] = scorer(AttackedController(controller, attack))
            bar.update()
        entry["lipschitz"] = lipschitz_entry(controller, plant.init_low, plant.init_high,
                                             plant.u_high.abs().max().item())
        results[name] = entry
        if logger is not None:
            for label, m in entry.items():
                if label != "lipschitz":
                    logger.log_scalar(f"evaluate/{name}/{label}/safe_rate", m["safe_rate"], step=0)
    bar.close()
    return {"attacks": [label for label, _, _ in settings], "methods": results,
            "wall_time_s": time.perf_counter() - start, "machine": machine()}


def evaluation_set_record(states: torch.Tensor, eval_cfg) -> dict:
    return {"kind": "cocktail.evaluation_states", "states": states, "eval": dict(eval_cfg)}
