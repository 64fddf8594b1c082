"""How far the verifier's attacked sets are from the attacked trajectories, from single initial states.

    python benchmarks/attacked_spread.py RUN [--controller kappa_star | --controller FILE] [--eps 0.05] [--starts 5]

From ``--starts`` initial states whose clean trajectory stays in X (sampled in X0), the observation attack of the
certified verifier (``|delta_i| <= eps * attack_scale_i``, fresh at every step) is propagated three ways:
- **verifier**: the zonotope of ``closed_loop_step``, as the certificate computes it, at the run's generator budget
  and at 10x that budget (order reduction is then not what loosens it);
- **without the gap**: the same, with each activation's relaxation reduced to the line midway between its two
  parallel lines (not sound: it shows what the gap between them costs, step after step);
- **sampled**: 4,000 trajectories under random corner attacks (a lower bound of the true attacked set).
Prints, at some steps, the widest dimension of each (the mean over the starts) and the step where the verifier's set
first leaves X. Prints only; docs/verification.md ("Why threed's ReLU kappa* is certified from none of X0 under
attack") quotes it.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir

from cocktail.affine import Affine
from cocktail.config import register
from cocktail.systems import make_plant
from cocktail.verify import bounds
from cocktail.verify.bounds import forward
from cocktail.verify.reach import closed_loop_step, exact_bounds, inside_X, sample_trajectories
from cocktail.verify.readers import load_layers

ROOT = Path(__file__).resolve().parents[1]
SHOWN = (1, 5, 10, 20, 35, 50, 75, 99)


def verifier_widths(layers, plant, x0, attack, generators: int) -> tuple[list[float], int | None]:
    """Per step, the widest dimension of the attacked zonotope from each point of x0 (mean), and where it left X."""
    Z, widths = Affine.from_box(x0, x0), []
    for t in range(plant.horizon):
        Z = closed_loop_step(layers, plant, Z, generators, attack)
        lo, hi = Z.box()
        widths.append((hi - lo).amax(-1).mean().item())
        if not inside_X(plant, lo, hi).all():
            return widths, t
    return widths, None


def midline(layer, l, u, parallel=False):
    """The line midway between the relaxation's two parallel lines, as both: no gap (unsound, for comparison only)."""
    _, c_l, a, c_u = RELAXATION(layer, l, u, True)
    return a, (c_l + c_u) / 2, a, (c_l + c_u) / 2


RELAXATION = bounds.relaxation


def sampled_widths(layers, plant, x0, attack, samples: int = 4000) -> list[float]:
    g = torch.Generator().manual_seed(0)
    u_lo, u_hi = exact_bounds(plant)["control"]
    s = x0.repeat_interleave(samples, 0)
    widths = []
    for _ in range(plant.horizon):
        delta = (torch.randint(0, 2, s.shape, generator=g).double() * 2 - 1) * attack
        s = plant.dynamics(s, forward(layers, s + delta).clamp(u_lo, u_hi), plant.tau, **plant.params)
        spread = s.reshape(len(x0), samples, -1)
        widths.append((spread.amax(1) - spread.amin(1)).amax(-1).mean().item())
    return widths


@torch.no_grad()
def main(run: Path, controller: str, eps: float, starts: int) -> None:
    register()
    torch.set_num_threads(1)
    system = json.loads((run / "stages" / "config.json").read_text())["system.name"]
    with initialize_config_dir(str(ROOT / "conf"), version_base="1.3"):
        cfg = compose("config", overrides=[f"system={system}"])
    plant = make_plant(cfg.system, cfg.reward)
    path = Path(controller)  # a file (ONNX or checkpoint), or the name of one of the run's exported controllers
    layers = load_layers(path if path.suffix else run / "controllers" / f"{controller}.onnx")
    attack = eps * plant.attack_scale.double()
    lo0, hi0 = exact_bounds(plant)["init"]
    safe_lo, safe_hi = exact_bounds(plant)["safe"]
    paths = sample_trajectories(layers, plant, lo0, hi0, plant.horizon, 200, 0)
    x0 = paths[((paths >= safe_lo) & (paths <= safe_hi)).all(-1).all(-1)][:starts, 0]
    generators = cfg.verifier.certified.attack_generators or cfg.verifier.reach.max_generators
    rows = {f"verifier, {generators} generators": verifier_widths(layers, plant, x0, attack, generators),
            f"verifier, {10 * generators} generators": verifier_widths(layers, plant, x0, attack, 10 * generators)}
    bounds.relaxation = midline
    try:
        rows["without the gap (unsound)"] = verifier_widths(layers, plant, x0, attack, generators)
    finally:
        bounds.relaxation = RELAXATION
    rows["sampled (random corners)"] = (sampled_widths(layers, plant, x0, attack), None)
    print(f"{system}, {controller}, eps {eps} (attack {attack.tolist()}), {len(x0)} starts; widest dimension, mean")
    print("| propagation | " + " | ".join(f"step {t}" for t in SHOWN) + " | leaves X at |")
    print("|---|" + "---|" * (len(SHOWN) + 1))
    for name, (widths, left) in rows.items():
        cells = [f"{widths[t - 1]:.3f}" if t <= len(widths) else "-" for t in SHOWN]
        print(f"| {name} | " + " | ".join(cells) + f" | {'-' if left is None else left + 1} |")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path)
    parser.add_argument("--controller", default="kappa_star")
    parser.add_argument("--eps", type=float, default=0.05)
    parser.add_argument("--starts", type=int, default=5)
    args = parser.parse_args()
    main(args.run, args.controller, args.eps, args.starts)
