"""The evaluate stage's batched simulation against one simulation per attack setting, on a finished run dir.

    python benchmarks/bench_evaluate.py outputs/sweep_paper/pairs/0

Re-evaluates every method of the run (its own config, its own evaluation states) both ways in one process, checks that
the numbers agree exactly and prints both times and their ratio (docs/benchmarks.md).
"""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from cocktail.attacks import AttackedController, make_attack
from cocktail.config import register
from cocktail.context import Context
from cocktail.evaluate import attack_settings, evaluate_methods
from cocktail.machine import machine
from cocktail.methods import load_methods

ROOT = Path(__file__).resolve().parents[1]


def main(run: Path) -> None:
    register()
    torch.set_num_threads(1)
    overrides = OmegaConf.load(run / ".hydra" / "overrides.yaml")
    with initialize_config_dir(str(ROOT / "conf"), version_base="1.3"):
        cfg = compose("config", overrides=[o for o in overrides if not o.startswith("hydra")])
    ctx = Context(cfg, run)
    methods = load_methods(ctx.experts, ctx.plant(), run)
    scorer, seed = ctx.evaluation, int(cfg.seed)
    start = time.perf_counter()
    batched = evaluate_methods(methods, scorer, cfg.attack, seed, progress=False)["methods"]
    t_batched = time.perf_counter() - start
    start, mismatches = time.perf_counter(), []
    for name, controller in methods.items():
        one_by_one = {"clean": scorer(controller)} | {
            label: scorer(AttackedController(controller, make_attack(a, eps, scorer.plant, seed=seed)))
            for label, a, eps in attack_settings(cfg.attack)}
        for label, m in one_by_one.items():
            b = batched[name][label]
            same_energy = (math.isnan(m["energy"]) and math.isnan(b["energy"])) or m["energy"] == b["energy"]
            if m["safe_rate"] != b["safe_rate"] or not same_energy:
                mismatches.append(f"{name} {label}")
    t_single = time.perf_counter() - start
    print(f"{run}: {len(methods)} methods x {1 + len(attack_settings(cfg.attack))} settings x {len(scorer.states)} "
          f"states: batched {t_batched:.1f} s, one simulation per setting {t_single:.1f} s, "
          f"ratio {t_single / t_batched:.2f}; mismatches: {mismatches or 'none'}; {machine()['processor']}, "
          f"{machine()['cpus']} cpus")


if __name__ == "__main__":
    main(Path(sys.argv[1]))
