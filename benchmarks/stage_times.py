"""Wall time of each pipeline stage, per run, from the run dirs of a (multi)run.

    python benchmarks/stage_times.py outputs/sweep_default

Stage times come from ``stages/<stage>.json`` (``wall_time_s`` where the stage records it) and the whole run's
time from the first and last timestamps of the run's ``main.log``.
"""

import json
import sys
from datetime import datetime
from pathlib import Path


def run_time(log: Path) -> float:
    stamps = [line[1:24] for line in log.read_text().splitlines() if line.startswith("[20")]
    first, last = (datetime.strptime(s, "%Y-%m-%d %H:%M:%S,%f") for s in (stamps[0], stamps[-1]))
    return (last - first).total_seconds()


def main(root: Path) -> None:
    print("| run | system | seed | mix (s) | switch (s) | distill (s) | evaluate (s) | verify (s) | whole run (s) |")
    print("|---|---|---|---|---|---|---|---|---|")
    for results in sorted(root.rglob("results.json")):
        run = results.parent
        r = json.loads(results.read_text())
        stage = {p.stem: json.loads(p.read_text()) for p in (run / "stages").glob("*.json")}
        distill = sum(v.get("wall_time_s", 0) for v in stage.get("distill", {}).values() if isinstance(v, dict))
        verify = sum(t or 0 for c in stage.get("verify", {}).values() for t in c.values()) if stage.get("verify") else 0
        cells = [stage.get("mix", {}).get("wall_time_s"), stage.get("switch", {}).get("wall_time_s"), distill,
                 stage.get("evaluate", {}).get("wall_time_s"), verify, run_time(run / "main.log")]
        print(f"| {run.relative_to(root)} | {r['system']} | {r['seed']} | "
              + " | ".join("-" if c is None else f"{c:.0f}" for c in cells) + " |")


if __name__ == "__main__":
    main(Path(sys.argv[1]))
