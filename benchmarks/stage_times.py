"""Wall time of each pipeline stage, per run, from the run dirs of a (multi)run; with --patience, what early stopping
would have done to each trainer of those runs; with --split, where each trainer's time went (its steps: rollouts and
backward passes; its validations; its checkpoints; a distilled student's DAgger rollouts are its wall less the rest,
and kappa*'s validations include its checks under attack).

    python benchmarks/stage_times.py outputs/sweep_default
    python benchmarks/stage_times.py outputs/sweep_default --patience 3 5 8
    python benchmarks/stage_times.py outputs/sweep_default --split

Stage times come from ``stages/<stage>.json`` (the scheduler's ``stage_wall_s``; in older run dirs the time between
a marker and the one before it in its process); ``total`` is the span of
the run's log (first to last line of ``main.log``), which includes plant, report and start-up.
"""

import json
import sys
from datetime import datetime
from pathlib import Path

STAGES = ["switch", "mix", "distill", "refine", "direct", "evaluate", "verify"]


MAIN = ["plant", "experts", "mix", "distill", "refine", "evaluate", "export", "verify", "report"]
LANE = ["switch", "direct"]  # the side lane's, started after plant (and experts)


def spans(run: Path) -> dict[str, float]:
    """Each finished stage's wall time: the scheduler's own clock where the marker has it (``stage_wall_s``), else
    (older run dirs) the time between its marker and the one before it in its process, which counts a stage's
    bookkeeping that its own ``wall_time_s`` leaves out (mix's A_W∇, distill's robustness checks)."""
    markers = {p.stem: p for p in (run / "stages").glob("*.json") if p.stem != "config"}
    out = {}
    for order in (MAIN, LANE):
        previous = markers.get("experts", markers.get("plant")) if order is LANE else None
        for name in order:
            if name not in markers:
                continue
            record = json.loads(markers[name].read_text())
            if "stage_wall_s" in record:
                out[name] = record["stage_wall_s"]
            elif previous is not None:
                out[name] = markers[name].stat().st_mtime - previous.stat().st_mtime
            previous = markers[name]
    return out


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
        wall = spans(run)
        cells = [wall.get(s) for s in STAGES]
        total = log_span(run / "main.log") if (run / "main.log").is_file() else None
        print(f"| {run.relative_to(root)} | {r['system']} | {r['seed']} | "
              + " | ".join("-" if c is None else f"{c:.0f}" for c in [*cells, total]) + " |")


def patience_table(root: Path, patiences: list[int]) -> None:
    """A trainer stopped by ``patience`` runs the full run's iterates up to the stop, so replaying a card's validation
    history through the selection (``cocktail.metrics.Selection``) gives exactly the iterate it would have chosen."""
    import math

    from cocktail.metrics import Selection

    def replay(history: list[dict], key: str, patience: int | None) -> tuple[str, dict, int | None]:
        selection, stale = Selection(), 0
        for i, h in enumerate(history):
            metrics = {k: math.nan if v is None else v for k, v in h.items() if k != key}
            stale = 0 if selection.offer(f"{key} {h[key]}", metrics, None) else stale + 1
            if patience is not None and stale >= patience and i < len(history) - 1:
                return *selection.chosen[:2], h[key]
        return *selection.chosen[:2], None

    def gap(kept: dict, best: dict) -> str:  # the early iterate's validation S_r and e against the full run's choice
        return (f"S_r {100 * (kept['safe_rate'] - best['safe_rate']):+.2f} pts, "
                f"e {100 * (kept['energy'] / best['energy'] - 1):+.1f} %")

    print("| run | trainer | chosen at | " + " | ".join(f"patience {p}" for p in patiences) + " |")
    print("|---|---|---|" + "---|" * len(patiences))
    for config in sorted(root.rglob("stages/config.json")):  # every run dir, finished or not
        run = config.parents[1]
        for name, card in trainer_cards(run).items():
            if "history" not in card:  # a refine candidate of an older run dir
                continue
            history = card["history"]
            key = next(k for k in ("frames", "iteration", "generation") if k in history[0])
            chosen, best, _ = replay(history, key, None)
            cells = []
            for p in patiences:
                kept, metrics, stop = replay(history, key, p)
                saved = 0 if stop is None else 1 - stop / history[-1][key]
                which = "same" if kept == chosen else f"**other** ({gap(metrics, best)})"
                cells.append(f"{which}, {100 * saved:.0f} % saved")
            print(f"| {run.relative_to(root)} | {name} | {chosen} | " + " | ".join(cells) + " |")


def trainer_cards(run: Path) -> dict[str, dict]:
    """Every trainer's card in a run: name -> the dict holding its ``history`` and ``seconds``."""
    cards = {}
    for stage in ("mix", "switch", "refine", "direct"):
        path = run / stage / "card.json"
        if not path.is_file():
            continue
        card = json.loads(path.read_text())
        if stage == "refine" and "candidates" in card:
            cards.update({f"refine:{n}": c for n, c in card["candidates"].items()})
        elif "history" in card:
            cards[stage] = card
        if isinstance(card.get("gradient"), dict) and "history" in card["gradient"]:
            cards["mix_gradient"] = card["gradient"]
    for student in ("kappa_D", "kappa_star"):  # the students' fits (kappa*: every strength tried), no history
        path = run / "distill" / f"{student}.json"
        training = json.loads(path.read_text()).get("training", {}) if path.is_file() else {}
        if "seconds" in training:
            split, checks = dict(training["seconds"]), training.get("robustness_check_s", 0.0)
            split["validation"] += checks  # kappa*'s checks under attack, which its wall_time_s leaves out
            cards[f"distill:{student}"] = {"wall_time_s": training["wall_time_s"] + checks, "seconds": split}
    return cards


def split_table(root: Path) -> None:
    print("| run | trainer | wall (s) | steps (s) | validation (s) | checkpoints (s) |")
    print("|---|---|---|---|---|---|")
    for results in sorted(root.rglob("results.json")):
        for name, card in trainer_cards(results.parent).items():
            split = card.get("seconds") or {}
            cells = [card.get("wall_time_s"), *(split.get(k) for k in ("steps", "validation", "checkpoints"))]
            print(f"| {results.parent.relative_to(root)} | {name} | "
                  + " | ".join("-" if c is None else f"{c:.1f}" for c in cells) + " |")


if __name__ == "__main__":
    if "--patience" in sys.argv:
        at = sys.argv.index("--patience")
        patience_table(Path(sys.argv[1]), [int(p) for p in sys.argv[at + 1:]])
    elif "--split" in sys.argv:
        split_table(Path(sys.argv[1]))
    else:
        main(Path(sys.argv[1]))
