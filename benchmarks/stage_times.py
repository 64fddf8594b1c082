"""Wall time of each pipeline stage, per run, from the run dirs of a (multi)run; with --patience, what early stopping
would have done to each PPO trainer (mix, switch) of those runs.

    python benchmarks/stage_times.py outputs/sweep_default
    python benchmarks/stage_times.py outputs/sweep_default --patience 3 5 8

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


def patience_table(root: Path, patiences: list[int]) -> None:
    """A trainer stopped by ``patience`` runs the full run's iterates up to the stop, so replaying a card's validation
    history through the selection (``cocktail.metrics.Selection``) gives exactly the iterate it would have chosen."""
    import math

    from cocktail.metrics import Selection

    def replay(history: list[dict], patience: int | None) -> tuple[str, int | None]:
        selection, stale = Selection(), 0
        for i, h in enumerate(history):
            metrics = {k: math.nan if v is None else v for k, v in h.items() if k != "frames"}
            stale = 0 if selection.offer(f"frames {h['frames']}", metrics, None) else stale + 1
            if patience is not None and stale >= patience and i < len(history) - 1:
                return selection.chosen[0], h["frames"]
        return selection.chosen[0], None

    print("| run | trainer | chosen at | " + " | ".join(f"patience {p}" for p in patiences) + " |")
    print("|---|---|---|" + "---|" * len(patiences))
    for card in sorted([*root.rglob("mix/card.json"), *root.rglob("switch/card.json")]):
        history = json.loads(card.read_text())["history"]
        chosen, _ = replay(history, None)
        cells = []
        for p in patiences:
            kept, stop = replay(history, p)
            saved = 0 if stop is None else 1 - stop / history[-1]["frames"]
            cells.append(f"{'same' if kept == chosen else '**other**'}, {100 * saved:.0f} % of the frames saved")
        print(f"| {card.parents[1].relative_to(root)} | {card.parent.name} | {chosen} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    if "--patience" in sys.argv:
        at = sys.argv.index("--patience")
        patience_table(Path(sys.argv[1]), [int(p) for p in sys.argv[at + 1:]])
    else:
        main(Path(sys.argv[1]))
