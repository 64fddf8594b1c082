"""Proof and performance side by side, per run: the exported controllers re-simulated on fresh states against the
share of X0 they are certified from, clean and under each attack budget, and what the proofs cost.

    python benchmarks/resimulate.py RUN [RUN ...]        # first: RUN/resimulation.json
    python benchmarks/proof_table.py RUN [RUN ...]

Reads each run's ``resimulation.json``, ``verification.json``, ``results.json`` and ``main.log``. The verify stage's
wall time is the span from the evaluate stage's last line to the report's first in ``main.log`` (so it includes the
export and the second process's start); the pipeline's is the log's whole span. Prints one row per run and
controller, then mean ± sample std over the runs of each system.
"""

from __future__ import annotations

import json
import math
import sys
from collections import defaultdict
from datetime import datetime
from pathlib import Path

import numpy as np

CONTROLLERS = ("kappa_D", "kappa_star", "direct")


def stamps(log: Path) -> list[tuple[datetime, str]]:
    out = []
    for line in log.read_text(errors="replace").splitlines():
        if line.startswith("[20"):
            out.append((datetime.strptime(line[1:24], "%Y-%m-%d %H:%M:%S,%f"), line))
    return out


def stage_times(log: Path) -> tuple[float | None, float | None]:
    """(verify stage, whole pipeline) wall seconds from the run's log."""
    lines = stamps(log) if log.is_file() else []
    if len(lines) < 2:
        return None, None
    evaluated = [t for t, line in lines if "] - evaluate: " in line]
    reported = [t for t, line in lines if "] - report: " in line]
    verify = (reported[-1] - evaluated[-1]).total_seconds() if evaluated and reported else None
    return verify, (lines[-1][0] - lines[0][0]).total_seconds()


def main(runs: list[Path]) -> None:
    print("| system | seed | controller | S_r fresh % / e | certified % of X0: clean / eps 0.05 / eps 0.1 "
          "| gap (points) | certification (s) | verify stage (s) | pipeline (s) |")
    print("|---|---|---|---|---|---|---|---|---|")
    per_system = defaultdict(list)
    for run in runs:
        results = json.loads((run / "results.json").read_text())
        fresh = json.loads((run / "resimulation.json").read_text())["controllers"]
        proofs = json.loads((run / "verification.json").read_text())["controllers"]
        verify_s, total_s = stage_times(run / "main.log")
        for name in CONTROLLERS:
            c = proofs.get(name, {}).get("certified", {})
            if name not in fresh or "certified_fraction_of_X0" not in c:
                continue
            attacked = [c.get("under_attack", {}).get(eps, {}).get("certified_fraction_of_X0") for eps in ("0.05", "0.1")]
            shares = [100 * c["certified_fraction_of_X0"], *(None if a is None else 100 * a for a in attacked)]
            seconds = c["time_s"] + sum(a.get("time_s", 0) for a in c.get("under_attack", {}).values())
            s_r, e = 100 * fresh[name]["safe_rate"], fresh[name]["energy"] or math.nan  # null: nothing safe
            cells = " / ".join("-" if v is None else f"{v:.2f}" for v in shares)
            clock = " | ".join("-" if v is None else f"{v:.0f}" for v in (verify_s, total_s))
            print(f"| {results['system']} | {results['seed']} | {name} | {s_r:.2f} / {e:.1f} | {cells} | "
                  f"{s_r - shares[0]:.2f} | {seconds:.0f} | {clock} |")
            if name == "kappa_star":
                per_system[results["system"]].append([s_r, e, shares[0], s_r - shares[0],
                                                      np.nan if shares[1] is None else shares[1]])
    print("\n| system | runs | kappa* S_r fresh % | e | certified % of X0 | gap (points) | certified at eps 0.05 |")
    print("|---|---|---|---|---|---|---|")
    for system, rows in per_system.items():
        cols = np.array(rows).T
        stat = lambda x: f"{np.nanmean(x):.2f} ± {np.nanstd(x, ddof=1) if len(x) > 1 else 0:.2f}"  # noqa: E731
        print(f"| {system} | {len(rows)} | " + " | ".join(stat(x) for x in cols) + " |")


if __name__ == "__main__":
    main([Path(p) for p in sys.argv[1:]])
