"""Tightness of the reachable sets: the last set's width over the simulated hull's width, per state dimension.

    python benchmarks/tightness.py OSCILLATOR_RUN CARTPOLE_RUN [--max-boxes 4096]

On each run's kappa* (``controllers/kappa_star.onnx``), from the pipeline's default reach box and from a box 10x
wider, without splitting and with ``tightness=1.5`` (splitting where the set grows, up to 24 rounds and
``--max-boxes`` sub-boxes). The oscillator
is measured disturbance-free: with its disturbance, 10,000 random disturbance sequences never come near the worst case
a sound set must contain, so the ratio would measure the sampling, not the set. Writes
``benchmarks/results/tightness.json`` (``tightness_<max-boxes>.json`` with another ``--max-boxes``).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir

from cocktail.config import register
from cocktail.machine import machine
from cocktail.systems import make_plant
from cocktail.verify.reach import reach
from cocktail.verify.readers import load_layers

ROOT = Path(__file__).resolve().parents[1]
CASES = {  # system -> (overrides, today's box, steps): conf/tuning/<system>.yaml's reach cases
    "oscillator": (["system.disturbance=[0.0,0.0]"], ([0.5, 0.5], [0.55, 0.55]), 30),
    "cartpole": ([], ([-0.01] * 4, [0.01] * 4), 20),
}


def widened(lo: torch.Tensor, hi: torch.Tensor, factor: float) -> tuple[torch.Tensor, torch.Tensor]:
    """The box ``factor`` times wider, same lower corner where today's is not centred on 0 (the oscillator's
    [0.5, 0.55] becomes [0.5, 1.0]), same centre otherwise."""
    if (lo + hi).abs().max() < 1e-12:
        return lo * factor, hi * factor
    return lo, lo + (hi - lo) * factor


def main(runs: list[Path], max_boxes: int) -> None:
    register()
    torch.set_num_threads(1)
    rows = []
    for run in runs:
        system = json.loads((run / "results.json").read_text())["system"]
        overrides, (lo, hi), steps = CASES[system]
        with initialize_config_dir(str(ROOT / "conf"), version_base="1.3"):
            cfg = compose("config", overrides=[f"system={system}", *overrides])
        plant = make_plant(cfg.system, cfg.reward)
        layers = load_layers(run / "controllers" / "kappa_star.onnx")
        lo, hi = torch.tensor(lo, dtype=torch.float64), torch.tensor(hi, dtype=torch.float64)
        for factor in (1, 10):
            b_lo, b_hi = widened(lo, hi, factor)
            for splits, tightness in ((0, None), (24, 1.5)):
                r = reach(layers, plant, b_lo, b_hi, steps, max_splits=splits, tightness=tightness,
                          max_boxes=max_boxes)
                rows.append({"system": system, "run": str(run), "box": [b_lo.tolist(), b_hi.tolist()],
                             "steps": steps, "tightness_target": tightness, "verdict": r.verdict,
                             "sub_boxes": r.partitions, "ratio": r.tightness, "time_s": r.time_s})
                print(f"{system:10s} box x{factor:<2d} target {tightness}: {r.verdict:7s} {r.partitions:5d} sub-boxes "
                      f"ratio {', '.join(f'{x:.2f}' for x in r.tightness)}  {r.time_s:.1f} s")
    out = ROOT / "benchmarks" / "results" / ("tightness.json" if max_boxes == 4096 else f"tightness_{max_boxes}.json")
    out.write_text(json.dumps({"rows": rows, "machine": machine(), "command": " ".join(sys.argv)}, indent=2) + "\n")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("runs", type=Path, nargs="+")
    parser.add_argument("--max-boxes", type=int, default=4096, help="cap on the initial sub-boxes (reach's max_boxes)")
    args = parser.parse_args()
    main(args.runs, args.max_boxes)
