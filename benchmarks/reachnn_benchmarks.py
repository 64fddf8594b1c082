"""The ReachNN closed-loop benchmarks 1-6 (x 4 networks each), verified here and compared with POLAR's published runs.

    python benchmarks/reachnn_benchmarks.py NETWORKS [--only 1,3] [--substeps 10]

NETWORKS is a directory holding the benchmarks' text networks (``nn_1_relu``, ``nn_1_tanh``, ...; searched
recursively, e.g. a clone of github.com/ChaoHuang2018/POLAR_Tool's ``examples/``). They are GPL and are not shipped
with Cocktail. Writes ``benchmarks/results/reachnn.json`` and prints one row per network.

The question of every case is POLAR's: does the reachable set at the last step lie inside the target box (a box on
x0, x1; the other states are free)? Ours: the reach verifier (``cocktail.verify.reach``; the plants are ``cocktail/verify/reachnn.py``) with the ODE's flow enclosed
soundly, initial box split where unproved. Verdicts: Safe (proved), Unsafe (one of 10,000 simulated trajectories
misses the target), Unknown. POLAR prints Yes (proved) or No (not proved). Our time includes the 10,000 simulated
trajectories; POLAR's is its set computation, on its authors' machine, 12 threads.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

from cocktail.machine import machine
from cocktail.verify.polar import read_polar
from cocktail.verify.reach import reach
from cocktail.verify.reachnn import BENCHMARKS, Benchmark

ROOT = Path(__file__).resolve().parents[1]


# POLAR's own recorded runs (symbolic remainder on), (verdict, seconds): github.com/ChaoHuang2018/POLAR_Tool,
# examples/benchmark<N>/outputs/reachnn_benchmark_<N>_<net>_1.txt
POLAR = {
    1: {"relu": ("Yes", 0.640), "sigmoid": ("Yes", 0.988), "tanh": ("Yes", 1.965), "relu_tanh": ("Yes", 0.703)},
    2: {"relu": ("Yes", 0.153), "sigmoid": ("Yes", 0.573), "tanh": ("Yes", 1.881), "relu_tanh": ("Yes", 0.821)},
    3: {"relu": ("Yes", 2.107), "sigmoid": ("Yes", 4.593), "tanh": ("Yes", 4.393), "relu_sigmoid": ("No", 2.364)},
    4: {"relu": ("Yes", 0.157), "sigmoid": ("No", 0.261), "tanh": ("No", 0.280), "relu_tanh": ("Yes", 0.163)},
    5: {"relu": ("Yes", 3.398), "sigmoid": ("No", 5.938), "tanh": ("Yes", 6.159), "relu_tanh": ("Yes", 3.281)},
    6: {"relu": ("Yes", 0.326), "sigmoid": ("Yes", 0.689), "tanh": ("Yes", 0.698), "relu_tanh": ("Yes", 0.313)},
}


def find_network(root: Path, b: Benchmark, net: str) -> Path | None:
    hits = sorted(p for p in root.rglob(f"nn_{b.number}_{net}") if p.is_file())
    return hits[0] if hits else None


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("networks", type=Path, help="directory with the benchmarks' text networks (nn_<N>_<net>)")
    parser.add_argument("--only", default="", help="comma-separated benchmark numbers (default: all)")
    parser.add_argument("--substeps", type=int, default=None,
                        help="flow-enclosure substeps per control period (default: each benchmark's own)")
    parser.add_argument("--max-splits", type=int, default=6)
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "reachnn.json")
    args = parser.parse_args()
    if not args.networks.is_dir():
        sys.exit(f"networks directory not found: {args.networks}")
    only = {int(x) for x in args.only.split(",") if x}
    torch.set_num_threads(1)
    rows = []
    for b in BENCHMARKS:
        if only and b.number not in only:
            continue
        env = b.plant(args.substeps)
        lo, hi = torch.tensor(b.init_low, dtype=torch.float64), torch.tensor(b.init_high, dtype=torch.float64)
        for net, (polar_verdict, polar_s) in POLAR[b.number].items():
            path = find_network(args.networks, b, net)
            if path is None:
                print(f"B{b.number} {net:12s} network nn_{b.number}_{net} not found under {args.networks}: skipped")
                continue
            layers = read_polar(path)
            start = time.perf_counter()
            res = reach(layers, env, lo, hi, b.steps, max_splits=args.max_splits, target=b.target())
            seconds = time.perf_counter() - start
            same = (res.verdict == "Safe") == (polar_verdict == "Yes")
            rows.append({"benchmark": b.number, "network": net, "substeps": env.substeps, "verdict": res.verdict, "seconds": seconds,
                         "partitions": res.partitions, "polar_verdict": polar_verdict, "polar_seconds": polar_s,
                         "same_verdict": same, "time_ratio": seconds / polar_s,
                         "tightness_final": res.tightness})
            print(f"B{b.number} {net:12s} ours {res.verdict:7s} {seconds:7.2f} s ({res.partitions:3d} boxes)   "
                  f"POLAR {polar_verdict:3s} {polar_s:6.2f} s   ratio {seconds / polar_s:5.2f}"
                  f"{'' if same else '   DIFFERENT VERDICT'}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"rows": rows, "max_splits": args.max_splits,
                                    "machine": machine(), "command": " ".join(sys.argv)}, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
