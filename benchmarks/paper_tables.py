"""Our Table I and Table II next to the paper's, from the paper sweep (benchmarks/paper_sweep.sh).

    python benchmarks/paper_tables.py outputs/sweep_paper

Per system: mean ± std over the seeds found, on the evaluation set, each cell "ours (paper)". S_r in %, e in the
results' energy unit (cartpole: per 30 N, as the paper), L the product of spectral norms divided by u_max (the paper's
unit). kappa_1 / kappa_2 are the run's two experts in config order. The 3-D row of the paper is set beside both
threed_release (the authors' released step, on which it was produced) and threed (the printed equations).
"""

from __future__ import annotations

import json
import statistics
import sys
from collections import defaultdict
from pathlib import Path

# The paper's Table I (S_r %, e, L) and Table II (S_r %, e), cocktail-paper.tex.
PAPER_I = {
    "oscillator": {"S_r": [85, 79.4, 88.4, 98, 98.4, 98.8], "e": [94.1, 97.9, 94.2, 96.3, 94.6, 86.2],
                   "L": [35.4, 15.1, None, None, 20.5, 7.6]},
    "3d": {"S_r": [91, 88.6, 96.8, 98.2, 97.6, 99], "e": [16.6, 16.6, 13.5, 12.7, 12.3, 11.8],
           "L": [251, 0.72, None, None, 12.1, 7.1]},
    "cartpole": {"S_r": [81.6, 84, 90.4, 99, 99, 98.6], "e": [106.1, 74.7, 84.8, 28.8, 29, 27.7],
                 "L": [359.7, 303.9, None, None, 126.1, 72.5]},
}
PAPER_II = {  # (kappa_D, kappa*) under attack and with noise, 10-15 % of the state bound
    "oscillator": {"attack": [(95.2, 837.3), (98.8, 132.1)], "noise": [(98.4, 383.8), (98.8, 98.9)]},
    "3d": {"attack": [(91.6, 149.2), (98.2, 25.7)], "noise": [(96, 61.3), (98.8, 15.5)]},
    "cartpole": {"attack": [(92.2, 30.6), (96, 29.1)], "noise": [(96.4, 31.1), (98.4, 28.1)]},
}
PAPER_ROW = {"oscillator": "oscillator", "threed_release": "3d", "threed": "3d", "cartpole": "cartpole"}
COLUMNS = ["kappa_1", "kappa_2", "A_S", "A_W", "kappa_D", "kappa_star"]


def cell(values: list[float], paper, fmt=".1f") -> str:
    values = [v for v in values if v is not None]
    ours = "-" if not values else (f"{statistics.mean(values):{fmt}}" + (
        f" ± {statistics.stdev(values):{fmt}}" if len(values) > 1 else ""))
    return f"{ours} ({'-' if paper is None else paper})"


def load(root: Path) -> dict:
    runs = defaultdict(list)
    for path in sorted(root.rglob("results.json")):
        r = json.loads(path.read_text())
        runs[r["system"]].append(r)
    return runs


def method_entries(r: dict) -> dict:
    experts = [n for n in r["methods"] if n.startswith("expert:")]
    names = dict(zip(["kappa_1", "kappa_2"], experts, strict=False)) | {n: n for n in COLUMNS[2:]}
    return {col: r["methods"][name] for col, name in names.items()}


def energy(entry: dict, setting: str = "clean"):
    m = entry[setting]
    return m.get("energy_normalised", m["energy"])


def main(root: Path) -> None:
    for system, runs in load(root).items():
        paper = PAPER_I[PAPER_ROW[system]]
        seeds = sorted(r["seed"] for r in runs)
        experts = [n.removeprefix("expert:") for n in runs[0]["methods"] if n.startswith("expert:")]
        print(f"\n**{system}** (experts {', '.join(experts)}; seeds {seeds}; ours (paper))\n")
        print("| | " + " | ".join(["κ1", "κ2", "A_S", "A_W", "κ_D", "κ*"]) + " |\n|---|" + "---|" * 6)
        entries = [method_entries(r) for r in runs]
        print("| S_r (%) | " + " | ".join(cell([100 * e[c]["clean"]["safe_rate"] for e in entries], paper["S_r"][i])
                                       for i, c in enumerate(COLUMNS)) + " |")
        print("| e | " + " | ".join(cell([energy(e[c]) for e in entries], paper["e"][i])
                                   for i, c in enumerate(COLUMNS)) + " |")
        print("| L / u_max | " + " | ".join(
            cell([e[c]["lipschitz"].get("spectral_product_normalised") for e in entries], paper["L"][i], ".2f")
            for i, c in enumerate(COLUMNS)) + " |")
    print("\n**Table II**: κ_D and κ* under FGSM and uniform noise (ours at 10 % / 15 % of the state bound; the paper's "
          "10-15 %), S_r % / e, ours (paper)\n")
    print("| system | κ_D FGSM 0.1 / 0.15 | κ* FGSM 0.1 / 0.15 | κ_D noise 0.1 / 0.15 | κ* noise 0.1 / 0.15 |")
    print("|---|---|---|---|---|")
    for system, runs in load(root).items():
        p = PAPER_II[PAPER_ROW[system]]
        cells = []
        for kind, key in (("fgsm", "attack"), ("noise", "noise")):
            for j, name in enumerate(("kappa_D", "kappa_star")):
                ours = []
                for eps in ("0.1", "0.15"):
                    sr = [100 * r["methods"][name][f"{kind}@{eps}"]["safe_rate"] for r in runs]
                    e = [energy(r["methods"][name], f"{kind}@{eps}") for r in runs]
                    ours.append(f"{statistics.mean(sr):.1f} / {statistics.mean([v for v in e if v is not None]):.1f}")
                cells.append(f"{'; '.join(ours)} ({p[key][j][0]} / {p[key][j][1]})")
        order = [cells[0], cells[1], cells[2], cells[3]]
        print(f"| {system} | " + " | ".join(order) + " |")


if __name__ == "__main__":
    main(Path(sys.argv[1]))
