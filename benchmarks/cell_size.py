"""How small must a cell of X0 be for its reachable sets to last the whole horizon?

    python benchmarks/cell_size.py RUN [--controller kappa_star] [--cells 64] [--half-widths 0.0125,0.005,0.002,0.001]

``--controller`` is a method of the run (``kappa_star``, ``kappa_D``, ``direct``) or ``expert:NAME``, one of the
run's network or linear experts (``expert:lqr``).

For each half-width h: ``--cells`` cubes of half-width h centred at uniform random points of X0 (seed 1), clipped to
X0, are propagated for the plant's horizon T with the certified verifier's zonotope step (no splitting, no absorbing
set), with 40 and with 100 generators. Prints the share proved (every set inside X for T steps), the median and smallest
step at which a cube's set leaves X, and the number of cubes of that size it would take to tile X0. This is what
docs/verification.md uses to say why cartpole's kappa* is not certified. Writes ``benchmarks/results/cell_size.json``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from cocktail.config import register
from cocktail.experts import build_expert
from cocktail.machine import machine
from cocktail.nets import as_layers
from cocktail.systems import make_plant
from cocktail.verify.reach import exact_bounds, inside_X, propagate
from cocktail.verify.readers import load_layers

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("run", type=Path)
    parser.add_argument("--controller", default="kappa_star")
    parser.add_argument("--cells", type=int, default=64)
    parser.add_argument("--half-widths", default="0.0125,0.005,0.002,0.001")
    args = parser.parse_args()
    register()
    torch.set_num_threads(1)
    overrides = [o for o in OmegaConf.load(args.run / ".hydra" / "overrides.yaml")
                 if not o.startswith(("stage=", "hydra.", "verifier"))]
    with initialize_config_dir(str(ROOT / "conf"), version_base="1.3"):
        cfg = compose("config", overrides=overrides)
    plant = make_plant(cfg.system, cfg.reward)
    if args.controller.startswith("expert:"):
        name = args.controller.removeprefix("expert:")
        layers = as_layers(build_expert(name, cfg.expert[name], plant, args.run))
    else:
        layers = load_layers(args.run / "controllers" / f"{args.controller}.pt")
    lo0, hi0 = exact_bounds(plant)["init"]
    g = torch.Generator().manual_seed(1)
    centres = lo0 + (hi0 - lo0) * torch.rand(args.cells, plant.state_dim, generator=g, dtype=torch.float64)
    rows = []
    for h in (float(x) for x in args.half_widths.split(",")):
        for generators in (40, 100):
            start = time.perf_counter()
            lo, hi = torch.maximum(centres - h, lo0), torch.minimum(centres + h, hi0)  # cubes clipped to X0
            boxes, ok = propagate(layers, plant, lo, hi, plant.horizon, generators)
            alive = torch.stack([inside_X(plant, b_lo, b_hi) for b_lo, b_hi in boxes])  # [T + 1, cells]
            left_at = torch.where(alive.all(0), plant.horizon + 1, (~alive).long().argmax(0))
            tiling = ((hi0 - lo0) / (2 * h)).prod().item()
            rows.append({"half_width": h, "max_generators": generators, "proved": ok.double().mean().item(),
                         "median_step_left_X": left_at.median().item(), "first_step_left_X": left_at.min().item(),
                         "cubes_to_tile_X0": tiling, "time_s": time.perf_counter() - start})
            print(f"h {h:<7g} generators {generators:3d}: proved {100 * rows[-1]['proved']:5.1f}%  sets leave X at "
                  f"step {rows[-1]['median_step_left_X']} (median), {rows[-1]['first_step_left_X']} (first)  "
                  f"X0 = {tiling:.2g} such cubes  {rows[-1]['time_s']:.1f} s")
    out = ROOT / "benchmarks" / "results" / "cell_size.json"
    out.write_text(json.dumps({"run": str(args.run), "system": cfg.system.name, "controller": args.controller,
                               "horizon": plant.horizon, "rows": rows, "machine": machine()}, indent=2) + "\n")


if __name__ == "__main__":
    main()
