"""Wall time of each pipeline stage, per run, from the run dirs of a (multi)run.

    python benchmarks/stage_times.py outputs/sweep_default

Stage times come from ``stages/<stage>.json`` (``wall_time_s`` where the stage records it); the last column is their
sum (plant and report take about a second each and are not recorded).
"""

import json
import sys
from pathlib import Path


def main(root: Path) -> None:
    print("| run | system | seed | mix (s) | switch (s) | distill (s) | evaluate (s) | verify (s) | sum (s) |")
    print("|---|---|---|---|---|---|---|---|---|")
    for results in sorted(root.rglob("results.json")):
        run = results.parent
        r = json.loads(results.read_text())
        stage = {p.stem: json.loads(p.read_text()) for p in (run / "stages").glob("*.json")}
        distill = sum(v.get("wall_time_s", 0) for v in stage.get("distill", {}).values() if isinstance(v, dict))
        verify = sum(t or 0 for c in stage.get("verify", {}).values() for t in c.values()) if stage.get("verify") else 0
        cells = [stage.get("mix", {}).get("wall_time_s"), stage.get("switch", {}).get("wall_time_s"), distill,
                 stage.get("evaluate", {}).get("wall_time_s"), verify]
        cells.append(sum(c or 0 for c in cells))
        print(f"| {run.relative_to(root)} | {r['system']} | {r['seed']} | "
              + " | ".join("-" if c is None else f"{c:.0f}" for c in cells) + " |")


if __name__ == "__main__":
    main(Path(sys.argv[1]))
