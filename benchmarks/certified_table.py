"""The certified safe rate beside the empirical one, per run and controller, from ``benchmarks/certify_runs.sh``.

    python benchmarks/certified_table.py outputs/sweep_paper/pairs/0 outputs/sweep_paper/pairs/3 ...

Reads ``<run>/certified/<controller>/verification.json`` and the run's ``results.json`` (clean S_r on the evaluation
states) and prints docs/verification.md's tables: one row per run and controller, then mean +- std (sample) over the seeds.
"""

import json
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np


def box_label(box: dict | None) -> str:
    """A return box (safe forever) or a box safe for the certificate's horizon only (``returns`` false)."""
    if not box:
        return ""
    return f"{'return box' if box.get('returns', True) else 'horizon box'} ({box['period']} steps)"


def main(runs: list[Path]) -> None:
    print("| system | seed | controller | S_r empirical | evaluation states in certified cells | certified % of X0 "
          "| falsified % of X0 | time (s) | absorbing sets |")
    print("|---|---|---|---|---|---|---|---|---|")
    per_seed = defaultdict(list)  # (system, controller) -> [(empirical, certified states, time)]
    for run in runs:
        results = json.loads((run / "results.json").read_text())
        for name in ("kappa_D", "kappa_star", "direct"):
            path = run / "certified" / name / "verification.json"
            if not path.is_file():
                continue
            c = json.loads(path.read_text())["controllers"][name]["certified"]
            absorbing = [k for k, used in (("grid invariant", c.get("invariant_set") in ("grid", "used")),
                                           (box_label(c.get("return_box")), bool(c.get("return_box")))) if used]
            print(f"| {results['system']} | {results['seed']} | {name} | "
                  f"{100 * results['methods'][name]['clean']['safe_rate']:.1f} | "
                  f"{100 * c['evaluation_states_certified']:.1f} | {100 * c['certified_fraction_of_X0']:.1f} | "
                  f"{100 * c['falsified_fraction_of_X0']:.1f} | {c['time_s']:.1f} | {', '.join(absorbing) or 'none'} |")
            per_seed[results["system"], name].append((100 * results["methods"][name]["clean"]["safe_rate"],
                                                      100 * c["evaluation_states_certified"], c["time_s"]))
    print("\n| system | controller | seeds | S_r empirical | evaluation states in certified cells | gap (points) "
          "| time (s) |")
    print("|---|---|---|---|---|---|---|")
    for (system, name), rows in per_seed.items():
        emp, cert, secs = np.array(rows).T
        stat = lambda x: f"{x.mean():.1f} ± {x.std(ddof=1) if len(x) > 1 else 0:.1f}"  # sample std, as the report
        print(f"| {system} | {name} | {len(rows)} | {stat(emp)} | {stat(cert)} | {stat(emp - cert)} | {stat(secs)} |")


if __name__ == "__main__":
    main([Path(p) for p in sys.argv[1:]])
