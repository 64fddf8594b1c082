"""Seconds per closed-loop training iteration: one rollout of the whole horizon, forward and backward.

    python benchmarks/closed_loop_speed.py system=cartpole --batch 1024 256

Times :meth:`cocktail.closed_loop.ClosedLoop.rollout` for the plant's linear candidate (its LQR) and a 2x64 tanh
controller (``direct``'s architecture), one thread, on fresh states from X0; prints the minimum over ``--repeats``
of the mean over ``--iterations`` (the minimum is the least disturbed by other work on the machine).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir

from cocktail.closed_loop import ClosedLoop
from cocktail.config import register
from cocktail.context import Context
from cocktail.nets import MLPController, MLPSpec
from cocktail.provable import linear_start
from cocktail.systems import sample_box

CONF = Path(__file__).resolve().parent.parent / "conf"


def seconds_per_iteration(loop: ClosedLoop, controller, batch: int, iterations: int, repeats: int) -> float:
    plant, g = loop.plant, torch.Generator().manual_seed(0)
    s0 = sample_box(plant.init_low, plant.init_high, batch, g)
    noise = (2 * torch.rand((plant.horizon, batch, plant.state_dim), generator=g) - 1) * plant.disturbance
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        for _ in range(iterations):
            penalty, energy, settle = loop.rollout(controller, s0, noise)
            (penalty.mean() + energy.mean() + settle.mean()).backward()
        best = min(best, (time.perf_counter() - start) / iterations)
    return best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("overrides", nargs="*", help="Hydra overrides, as for python -m cocktail.main")
    parser.add_argument("--batch", type=int, nargs="+", default=[1024])
    parser.add_argument("--iterations", type=int, default=4)
    parser.add_argument("--repeats", type=int, default=6)
    args = parser.parse_args()
    torch.set_num_threads(1)
    register()
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        cfg = compose("config", overrides=args.overrides)
    plant = Context(cfg, Path(".")).plant()
    loop = ClosedLoop(plant, cfg.direct.margin, cfg.direct.sharpness)
    u_max = torch.maximum(plant.u_low.abs(), plant.u_high.abs()).tolist()
    with torch.random.fork_rng():
        torch.manual_seed(0)
        tanh = MLPController(MLPSpec(plant.obs_dim, plant.control_dim, [64, 64], "tanh", "tanh", u_max))
    for name, controller in (("linear", linear_start(plant)), ("2x64 tanh", tanh)):
        for batch in args.batch:
            s = seconds_per_iteration(loop, controller, batch, args.iterations, args.repeats)
            print(json.dumps({"controller": name, "batch": batch, "seconds_per_iteration": round(s, 4)}))


if __name__ == "__main__":
    main()
