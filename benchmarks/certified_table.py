"""The certified safe rate beside the empirical one, per run and controller, from ``benchmarks/certify_runs.sh``.

    python benchmarks/certified_table.py outputs/sweep_paper/pairs/0 outputs/sweep_paper/pairs/3 ...

Reads ``<run>/certified/<controller>/verification.json`` and the run's ``results.json`` (clean S_r on the evaluation
states) and prints docs/verification.md's table.
"""

import json
import sys
from pathlib import Path


def main(runs: list[Path]) -> None:
    print("| system | seed | controller | S_r empirical | evaluation states in certified cells | certified % of X0 "
          "| falsified % of X0 | time (s) | absorbing sets |")
    print("|---|---|---|---|---|---|---|---|---|")
    for run in runs:
        results = json.loads((run / "results.json").read_text())
        for name in ("kappa_D", "kappa_star", "direct"):
            path = run / "certified" / name / "verification.json"
            if not path.is_file():
                continue
            c = json.loads(path.read_text())["controllers"][name]["certified"]
            absorbing = [k for k, used in (("grid invariant", c.get("invariant_set") in ("grid", "used")),
                                           (f"return box ({c['return_box']['period']} steps)" if c.get("return_box")
                                            else "", bool(c.get("return_box")))) if used]
            print(f"| {results['system']} | {results['seed']} | {name} | "
                  f"{100 * results['methods'][name]['clean']['safe_rate']:.1f} | "
                  f"{100 * c['evaluation_states_certified']:.1f} | {100 * c['certified_fraction_of_X0']:.1f} | "
                  f"{100 * c['falsified_fraction_of_X0']:.1f} | {c['time_s']:.1f} | {', '.join(absorbing) or 'none'} |")


if __name__ == "__main__":
    main([Path(p) for p in sys.argv[1:]])
