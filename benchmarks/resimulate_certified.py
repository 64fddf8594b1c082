"""Independent re-simulation of every certified box of a run: is what the verifier proved true?

    python benchmarks/resimulate_certified.py RUN_DIR [RUN_DIR ...] [--interior 8] [--seed 99]

For every partition file the certified verifier wrote (``figures/certified_<controller>.pt``, and
``certified_<controller>_eps<eps>.pt`` under attack), takes the corners (up to 16) and ``--interior`` random points of
every certified box and closes the loop by another path than the verifier's: the exported ONNX controller
(``controllers/<controller>.onnx``, run in onnxruntime) and the plant's dynamics function in a plain torch loop, for
the certified horizon (a continuous-time plant's ODE by RK4, 100 float64 steps a period), with random disturbances within the plant's bound. Under attack every starting state is also
run under three attacks within the budget: random corners of the box, a constant one (the corner that points at X's
nearest face, held for the whole horizon) and one that shows the controller a state nearer X's centre at every step.
Prints, per partition file, the trajectories run and how many left X; any one is a soundness defect. Writes
``RUN_DIR/certified_resimulation.json``.
"""

from __future__ import annotations

import argparse
import itertools
from pathlib import Path

import numpy as np
import onnxruntime
import torch
from omegaconf import OmegaConf
from resimulate import step_function  # a sibling script: benchmarks/ is on the path when run as one

from cocktail.io import save_json


def starts(lo: torch.Tensor, hi: torch.Tensor, interior: int, g: torch.Generator) -> torch.Tensor:
    """The corners (the first 16 of them) and ``interior`` random points of each box [K, n]: [K * m, n]."""
    n = lo.shape[-1]
    corners = torch.tensor(list(itertools.product([0.0, 1.0], repeat=n))[:16], dtype=lo.dtype)  # [C, n]
    u = torch.cat([corners.expand(len(lo), -1, -1), torch.rand((len(lo), interior, n), generator=g, dtype=lo.dtype)], 1)
    return (lo.unsqueeze(1) + (hi - lo).unsqueeze(1) * u).reshape(-1, n)


def resimulate_partition(path: Path, run_dir: Path, cfg, interior: int, seed: int) -> dict:
    part = torch.load(path, weights_only=True)
    system = cfg.system
    dynamics = step_function(system)
    params = {k: float(v) for k, v in system.params.items()}
    t64 = lambda v: torch.tensor(list(v), dtype=torch.float64)  # noqa: E731
    safe_lo, safe_hi, dist = t64(system.safe.low), t64(system.safe.high), t64(system.disturbance)
    u_lo, u_hi = t64(system.control.low), t64(system.control.high)
    name = path.stem.removeprefix("certified_").split("_eps")[0]
    session = onnxruntime.InferenceSession(str(run_dir / "controllers" / f"{name}.onnx"),
                                           providers=["CPUExecutionProvider"])
    g = torch.Generator().manual_seed(seed)
    certified = part["certified"]
    s0 = starts(part["boxes_low"][certified], part["boxes_high"][certified], interior, g)
    attack = part.get("attack")
    centre = torch.where(safe_lo.isfinite() & safe_hi.isfinite(), (safe_lo + safe_hi) / 2, 0.0)
    attacks = {"none": None} if attack is None else {"random corners": "random", "constant": "constant",
                                                     "toward X's centre": "centre"}
    out = {"file": str(path), "certified_boxes": int(certified.sum()), "steps": int(part["steps"])}
    for label, kind in attacks.items():
        s, left = s0.clone(), torch.zeros(len(s0), dtype=torch.bool)
        if kind == "constant":  # the corner of the attack box that points at X's nearest face
            fixed = attack * torch.sign(s0 - centre).where(s0 != centre, torch.ones_like(s0))
        for _ in range(int(part["steps"])):
            if kind is None:
                seen = s
            elif kind == "random":
                seen = s + attack * torch.sign(torch.rand(s.shape, generator=g, dtype=s.dtype) - 0.5)
            elif kind == "constant":
                seen = s + fixed
            else:
                seen = s - attack * torch.sign(s - centre)
            u = torch.from_numpy(session.run(None, {"state": seen.numpy().astype(np.float32)})[0]).double()
            w = (2 * torch.rand(s.shape, generator=g, dtype=s.dtype) - 1) * dist
            s = dynamics(s, torch.minimum(torch.maximum(u, u_lo), u_hi), float(system.tau), **params) + w
            left |= ~(((s >= safe_lo) & (s <= safe_hi)).all(-1) & torch.isfinite(s).all(-1))
        out[label] = {"trajectories": len(s0), "left_X": int(left.sum())}
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("runs", nargs="+", type=Path)
    parser.add_argument("--interior", type=int, default=8)
    parser.add_argument("--seed", type=int, default=99)
    args = parser.parse_args()
    torch.set_num_threads(1)
    for run in args.runs:
        cfg = OmegaConf.load(run / ".hydra" / "config.yaml")
        rows = [resimulate_partition(p, run, cfg, args.interior, args.seed)
                for p in sorted((run / "figures").glob("certified_*.pt"))]
        save_json(rows, run / "certified_resimulation.json")
        for r in rows:
            checks = "; ".join(f"{k}: {v['left_X']} of {v['trajectories']} left X" for k, v in r.items()
                               if isinstance(v, dict))
            print(f"{run} {Path(r['file']).name}: {r['certified_boxes']} certified boxes, {r['steps']} steps; {checks}")


if __name__ == "__main__":
    main()
