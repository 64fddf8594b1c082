"""Wall time of each pipeline stage, per run, from the run dirs of a (multi)run.

    python benchmarks/stage_times.py outputs/sweep_default

Stage times come from ``stages/<stage>.json`` (``wall_time_s`` where the stage records it); ``total`` is the span of
the run's log (first to last line of ``main.log``), which includes plant, report and start-up.
"""

import json
import sys
from datetime import datetime
from pathlib import Path

STAGES = ["switch", "mix", "distill", "refine", "direct", "evaluate", "verify"]


def seconds(stage: dict, name: str) -> float | None:
    if name == "distill":  # one entry per student
        return sum(v.get("wall_time_s", 0) for v in stage.values() if isinstance(v, dict)) or None
    if name == "verify":  # controller -> verifier -> time
        return sum(t or 0 for k, c in stage.items() if k != "reads" for t in c.values()) or None
    return stage.get("wall_time_s")


def log_span(log: Path) -> float | None:
    stamps = [line[1:24] for line in log.read_text(errors="replace").splitlines() if line.startswith("[20")]
    if len(stamps) < 2:
        return None
    parse = lambda s: datetime.strptime(s, "%Y-%m-%d %H:%M:%S,%f")  # noqa: E731
    return (parse(stamps[-1]) - parse(stamps[0])).total_seconds()


def main(root: Path) -> None:
    print("| run | system | seed | " + " | ".join(f"{s} (s)" for s in STAGES) + " | total (s) |")
    print("|---|---|---|" + "---|" * (len(STAGES) + 1))
    for results in sorted(root.rglob("results.json")):
        run = results.parent
        r = json.loads(results.read_text())
        stage = {p.stem: json.loads(p.read_text()) for p in (run / "stages").glob("*.json") if p.stem != "config"}
        cells = [seconds(stage.get(s, {}), s) for s in STAGES]
        total = log_span(run / "main.log") if (run / "main.log").is_file() else None
        print(f"| {run.relative_to(root)} | {r['system']} | {r['seed']} | "
              + " | ".join("-" if c is None else f"{c:.0f}" for c in [*cells, total]) + " |")


if __name__ == "__main__":
    main(Path(sys.argv[1]))
