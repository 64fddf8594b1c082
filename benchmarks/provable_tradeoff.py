"""Proof against nonlinearity and energy: refine's LQR-started ReLU candidate trained under several settings, each one
certified on X0 and measured for how far from linear it is on the states its closed loop visits.

    python benchmarks/provable_tradeoff.py [--system cartpole] [--seed 0] \
        [--setting "margin=1.5,stability_weight=30" --setting "margin=0.5,lr=0.1" ...]

Each setting overrides ``refine.lqr_network.*``, or any dotted key it names (``refine.eval_every=10``), of the
pipeline's own candidate (``cocktail.provable.lqr_network``, trained by ``cocktail.closed_loop.train_closed_loop``
with the refine stage's settings and selection on the validation states). Reported per setting: validation S_r and e,
the certified share of X0 (the verify stage's certified verifier, clean), and on 5,000 fresh states of X0 (seed 3) and
every state their loops visit: how many of the neurons are ever inactive, and the residual of the best affine fit of u
(RMS, over the RMS of u): 0 is a linear controller. Writes benchmarks/results/provable_tradeoff.json.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir

from cocktail.closed_loop import ClosedLoop, train_closed_loop
from cocktail.config import register
from cocktail.machine import machine
from cocktail.metrics import Scorer
from cocktail.nets import as_layers
from cocktail.provable import candidate_settings, lqr_network_start
from cocktail.systems.base import make_plant
from cocktail.systems.plant import validation_states
from cocktail.verify.certify import certified_safe_rate

ROOT = Path(__file__).resolve().parents[1]
DEFAULTS = ["margin=1.5,stability_weight=30", "margin=0.5,stability_weight=30,lr=0.1",
            "margin=0.5,stability_weight=0,lr=0.1"]


def nonlinearity(net, plant, states: int = 5000, seed: int = 3) -> dict:
    """Neurons ever inactive on the visited states, and the best affine fit's residual RMS over u's RMS."""
    loop = ClosedLoop(plant, 0.1, 20.0)
    s0 = plant.init.sample(states, torch.Generator().manual_seed(seed))
    with torch.no_grad():
        loop.rollout(net, s0, torch.zeros(plant.horizon, states, plant.state_dim))
        visited = torch.cat([s0, loop.visited])
        inactive = net.net[0](visited) <= 0
        u = net(visited).double()
        X = torch.cat([visited.double(), torch.ones(len(visited), 1, dtype=torch.float64)], 1)
        residual = X @ torch.linalg.lstsq(X, u).solution - u
    fit = float(residual.pow(2).mean().sqrt() / u.pow(2).mean().sqrt())
    return {"visited": len(visited), "neurons_ever_inactive": int(inactive.any(0).sum()), "neurons": inactive.shape[1],
            "affine_residual": fit}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--system", default="cartpole")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--setting", action="append", help="k=v,... over refine.lqr_network (repeatable)")
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "provable_tradeoff.json")
    args = parser.parse_args()
    torch.set_num_threads(1)
    register()
    rows = []
    for setting in args.setting or DEFAULTS:
        # a key of refine.lqr_network, or a whole dotted key (refine.eval_every=10)
        overrides = [kv if "." in kv.split("=")[0] else f"refine.lqr_network.{kv}" for kv in setting.split(",") if kv]
        with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
            cfg = compose("config", overrides=[f"system={args.system}", f"seed={args.seed}", *overrides])
        plant = make_plant(cfg.system, cfg.reward, 1, args.seed)
        scorer = Scorer(cfg.system, cfg.reward, validation_states(plant, cfg.eval), seed=cfg.seed,
                        same_safety_level=cfg.eval.same_safety_level)
        start = time.perf_counter()
        net = lqr_network_start(cfg, plant)
        train = candidate_settings(cfg.refine, "lqr_network")
        net, card = train_closed_loop(net, plant, train, scorer, "lqr_network",
                                      attack_box=plant.attack_box(train.attack_frac), progress=False)
        trained = time.perf_counter() - start
        proof = certified_safe_rate(as_layers(net), plant, cfg.verifier, args.seed)
        row = {"setting": setting, "selected": card["selected"], "safe_rate": card["best"]["safe_rate"],
               "energy": card["best"]["energy"], "certified_fraction_of_X0": proof.certified_fraction,
               "falsified_fraction_of_X0": proof.falsified_fraction, "train_s": trained, "proof_s": proof.time_s,
               **nonlinearity(net, plant)}
        rows.append(row)
        print(f"{setting:45s} S_r {100 * row['safe_rate']:6.2f}  e {row['energy']:6.2f}  certified "
              f"{100 * row['certified_fraction_of_X0']:6.2f} %  neurons ever inactive "
              f"{row['neurons_ever_inactive']:3d}/{row['neurons']}  affine residual {row['affine_residual']:.3f}",
              flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"system": args.system, "seed": args.seed, "rows": rows, "machine": machine()},
                                   indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
