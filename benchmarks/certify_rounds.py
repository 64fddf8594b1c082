"""Where the certified verifier's time goes, round by round, for one controller of a run.

    python benchmarks/certify_rounds.py RUN [--controller direct] [--eps 0.05]

Runs the verify stage's proofs (``prove_budgets``) with the run's own config (clean, then under each ``--eps``
from the boxes certified below it), every part of X0 in one process, and prints, for every call of the zonotope
propagation and of the counterexample search, how many boxes it took, how many it proved and its seconds; the share
of X0 each round certifies follows from the counts (a round-k box is 1 / (cells^n 2^(k-1)) of X0). This is what docs/verification.md ("Cut again") used to
see that the last two split rounds carry most of threed's time. Prints only.
"""

from __future__ import annotations

import argparse
import functools
import time
from pathlib import Path

import torch
from omegaconf import OmegaConf

from cocktail.config import CertifiedConfig
from cocktail.systems import make_plant
from cocktail.verify import certify
from cocktail.verify.readers import load_layers
from cocktail.verify.run import prove_budgets


def timed(name: str, f):
    """``f`` (propagate or simulate_boxes, as certify calls them), printing its boxes, proved boxes and seconds."""
    @functools.wraps(f)
    def call(*args, **kwargs):
        start = time.perf_counter()
        out = f(*args, **kwargs)
        proved = f", steps {len(out[0]) - 1}, proved {int(out[1].sum())}" if name == "propagate" else ""
        print(f"  {name}: {len(args[2])} boxes{proved}, {time.perf_counter() - start:.1f} s", flush=True)
        return out
    return call


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("run", type=Path)
    parser.add_argument("--controller", default="direct")
    parser.add_argument("--eps", type=float, nargs="*", default=[0.05])
    args = parser.parse_args()
    torch.set_num_threads(1)
    cfg = OmegaConf.load(args.run / ".hydra" / "config.yaml")  # the run's own, as composed when it ran
    # a setting added to the schema since the run was made takes its default
    cfg.verifier.certified = OmegaConf.merge(OmegaConf.structured(CertifiedConfig), cfg.verifier.certified)
    plant = make_plant(cfg.system, cfg.reward)
    layers = load_layers(args.run / "controllers" / f"{args.controller}.onnx")
    certify.propagate = timed("propagate", certify.propagate)
    certify.simulate_boxes = timed("simulate", certify.simulate_boxes)
    cfg.verifier.certified.eps = args.eps
    start = time.perf_counter()
    proofs = prove_budgets(layers, plant, cfg.verifier, cfg.seed)  # every part of X0 in this one process
    print(f"{time.perf_counter() - start:.1f} s in all", flush=True)
    for eps, proof in zip([None, *sorted(args.eps)], proofs):
        r = proof.result
        print(f"{'clean' if eps is None else f'eps {eps:g}'}: certified {100 * r.certified_fraction:.2f} % of X0, "
              f"falsified {100 * r.falsified_fraction:.2f} %, {r.rounds} rounds, {r.time_s + proof.absorbers_s:.1f} s")

if __name__ == "__main__":
    main()
