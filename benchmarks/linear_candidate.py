"""Train refine's linear kappa* candidate alone and print its validation S_r, energy and certified shares.

    python benchmarks/linear_candidate.py system=cartpole refine.linear.energy_weight=30

The arguments are the pipeline's Hydra overrides. The candidate starts at the plant's LQR and is refined as the
refine stage does (``refine`` with ``refine.linear.*`` over it), without the teacher term, which needs a run's A_W
(on cartpole, seed 0, it moved the energy by 0.02 N-steps). Everything is measured on the validation states: the
certified shares are those of the validation states inside cells the certified verifier proves, clean and under
the observation attack of budget ``--eps`` (x ``system.attack_scale``). Prints one JSON line.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir

from cocktail.closed_loop import train_closed_loop
from cocktail.config import register
from cocktail.context import Context
from cocktail.nets import as_layers
from cocktail.provable import linear_settings, linear_start
from cocktail.verify.certify import certified_safe_rate

CONF = Path(__file__).resolve().parent.parent / "conf"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("overrides", nargs="*", help="Hydra overrides, as for python -m cocktail.main")
    parser.add_argument("--eps", type=float, default=0.05, help="attack budget of the attacked certificate")
    args = parser.parse_args()
    torch.set_num_threads(1)
    register()
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        cfg = compose("config", overrides=args.overrides)
    ctx = Context(cfg, Path("."))  # no run dir is written: the validation states are drawn, not read
    plant = ctx.plant()
    train = linear_settings(cfg.refine)
    start = time.perf_counter()
    controller, card = train_closed_loop(linear_start(plant), plant, train, ctx.validation, "linear",
                                         attack_box=train.attack_frac * plant.attack_scale, progress=False)
    seconds = time.perf_counter() - start
    states, layers = ctx.validation.states, as_layers(controller)
    shares = {f"certified_eps{eps:g}": certified_safe_rate(layers, plant, cfg.verifier, int(cfg.seed), attack)
              .contains(states).double().mean().item()
              for eps, attack in ((0, None), (args.eps, args.eps * plant.attack_scale.double()))}
    print(json.dumps({"overrides": args.overrides, "selected": card["selected"], "safe_rate": card["best"]["safe_rate"],
                      "energy": card["best"]["energy"], **shares, "training_s": round(seconds, 1),
                      "gain": controller.net[0].weight.tolist()}))


if __name__ == "__main__":
    main()
