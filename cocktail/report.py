"""Reports: the paper's tables and figures from ``results.json``.

``python -m cocktail.report PATH`` aggregates every ``results.json`` under PATH (a run dir or a Hydra multirun
dir) into ``summary.md`` and ``summary.csv``: mean and standard deviation over seeds, and the per-seed values.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

import torch

from cocktail.attacks import AttackedController, make_attack
from cocktail.io import ArtefactError, load_json, save_bytes
from cocktail.methods import label as _label
from cocktail.methods import order as _order
from cocktail.metrics import Scorer, as_policy
from cocktail.plots import control_signals, maps, phase_portrait, png_bytes, slice_grid
from cocktail.rollout import alive_mask, simulate, trajectory_metrics
from cocktail.systems import ControlSystem, make_plant

log = logging.getLogger(__name__)


def _methods(results: dict) -> list[str]:
    return _order(results["methods"])


def _num(v, fmt: str) -> str:
    return "-" if v is None else format(v, fmt)


def energy_key(results: dict) -> str:
    any_clean = next(iter(results["methods"].values()))["clean"]
    return "energy_normalised" if "energy_normalised" in any_clean else "energy"


def markdown(results: dict, tables: tuple[str, ...] = ("I", "II", "attacks"), certified: dict | None = None) -> str:
    """Table I (S_r, e, L of every method; the certified S_r where ``certified``, method -> share, has it), Table II
    (kappa_D vs kappa* under attack), and every setting."""
    methods, ek = _methods(results), energy_key(results)
    unit = " (/ unit)" if ek == "energy_normalised" else ""
    head = "| | " + " | ".join(_label(m) for m in methods) + " |\n|---|" + "---|" * len(methods) + "\n"
    rows = {
        "S_r (%)": [_num(100 * results["methods"][m]["clean"]["safe_rate"], ".1f") for m in methods],
        **({"S_r certified (%): evaluation states in certified cells": [
            _num(None if m not in certified else 100 * certified[m], ".1f") for m in methods]} if certified else {}),
        f"e{unit}": [_num(results["methods"][m]["clean"][ek], ".1f") for m in methods],
        "L (spectral product, u in physical units)": [
            _num(results["methods"][m]["lipschitz"]["spectral_product"], ".1f") for m in methods],
        "L (spectral product, u / u_max: the paper's unit)": [
            _num(results["methods"][m]["lipschitz"].get("spectral_product_normalised"), ".2f") for m in methods],
        "L (sampled lower bound)": [_num(results["methods"][m]["lipschitz"]["sampled_lower"], ".1f") for m in methods],
    }
    out = [f"# Results: {results['system']}, seed {results['seed']}\n",
           f"{results['eval']['num_initial_states']} initial states (evaluation seed {results['eval']['seed']}); "
           f"energy e is the mean over safe trajectories of sum_t |u(t)|{unit}.\n",
           "## Table I: clean\n", head + "".join(f"| {k} | " + " | ".join(v) + " |\n" for k, v in rows.items())]
    attacks = results["attacks"]
    pair = [m for m in ("kappa_D", "kappa_star") if m in results["methods"]]
    if "II" in tables and pair and attacks:
        out.append("\n## Table II: κ_D against κ* under attack and noise (S_r % / e)\n")
        out.append("| setting | " + " | ".join(_label(m) for m in pair) + " |\n|---|" + "---|" * len(pair) + "\n")
        for a in attacks:
            cells = [f"{_num(100 * results['methods'][m][a]['safe_rate'], '.1f')} / "
                     f"{_num(results['methods'][m][a][ek], '.1f')}" for m in pair]
            out.append(f"| {a} | " + " | ".join(cells) + " |\n")
    if "attacks" not in tables:
        return "".join(out)
    out.append("\n## Safe rate (%) of every method in every setting, and the worst case over attacks\n")
    out.append("| method | clean | " + " | ".join(attacks) + " | worst |\n|---|---|" + "---|" * (len(attacks) + 1) + "\n")
    for m in methods:
        entry = results["methods"][m]
        rates = [entry[a]["safe_rate"] for a in attacks]
        worst = min(rates) if rates else entry["clean"]["safe_rate"]
        cells = [_num(100 * entry["clean"]["safe_rate"], ".1f")] + [_num(100 * r, ".1f") for r in rates]
        out.append(f"| {_label(m)} | " + " | ".join(cells) + f" | {100 * worst:.1f} |\n")
    out.append(f"\nEvaluation wall time: {results['wall_time_s']:.1f} s on {results['machine']['processor']} "
               f"({results['machine']['cpus']} CPUs), torch {results['machine']['torch']}.\n")
    return "".join(out)


def figure_attack_control(plant: ControlSystem, states: torch.Tensor, methods: dict, attack_cfg, attack_name: str,
                          eps: float, seed: int, system_name: str):
    """Fig. 3 of the paper: the normalised control signal u(t)/u_max under attack, kappa_D against kappa*."""
    names = [n for n in ("kappa_D", "kappa_star") if n in methods]
    # the first evaluation state from which both students are safe without attack: the same for both
    both_safe = torch.ones(len(states), dtype=torch.bool)
    for name in names:
        both_safe &= trajectory_metrics(simulate(plant, as_policy(methods[name]), states))["safe"]
    index = int(both_safe.nonzero()[0]) if both_safe.any() else 0
    signals = {}
    for name in names:
        attack = make_attack(attack_cfg, eps, plant, seed=seed)
        traj = simulate(plant, as_policy(AttackedController(methods[name], attack)), states)
        u = traj["next", "u"][index, :, 0] / plant.u_high[0]
        signals[_label(name)] = u[alive_mask(traj)[index]]
    start = ", ".join(f"{v:.2f}" for v in states[index].tolist())
    return control_signals(signals, f"{system_name}: control under {attack_name}@{eps:g} from s(0) = ({start})")


def figure_phase_portrait(plant: ControlSystem, states: torch.Tensor, controller, name: str, state_names: list[str],
                          system_name: str, max_lines: int = 60):
    """Trajectories from the evaluation set in the first two state dimensions; initial states marked safe/unsafe."""
    traj = simulate(plant, as_policy(controller), states)
    safe = trajectory_metrics(traj)["safe"]
    alive = alive_mask(traj)
    shown = range(min(max_lines, len(states)))
    paths = [traj["next", "state"][i][alive[i]] for i in shown]
    return phase_portrait(paths, [bool(safe[i]) for i in shown], states, safe, plant.safe_low, plant.safe_high,
                          state_names, f"{system_name}: {_label(name)}, S_r {100 * safe.float().mean():.1f}%")


def figure_safe_regions(system, reward, methods: dict, names: list[str], state_names: list[str], seed: int,
                        cells: int = 50):
    """The paper's Fig. 4: which initial states on a 2-D slice of X0 each method keeps safe (green) or not (red)."""
    plant = make_plant(system)
    grid, extent = slice_grid(plant.init_low, plant.init_high, cells)
    scorer = Scorer(system, reward, grid.reshape(-1, plant.state_dim), seed=seed)
    values = {}
    for name in names:
        safe = scorer.per_trajectory(methods[name])["safe"].reshape(cells, cells).float()
        values[f"{_label(name)}: {100 * safe.mean():.1f}% of the slice"] = safe
    rest = "" if plant.state_dim == 2 else " (other states at the centre of X0)"
    return maps(values, extent, state_names, f"{system.name}: initial states kept safe{rest}", cmap="RdYlGn",
                vmin=0, vmax=1)


def write_report(results: dict, figures: dict, run_dir: Path, logger=None) -> Path:
    """results.md and figures/*.png into the run dir (and the figures into TensorBoard)."""
    text = markdown(results, certified=certified_rates(run_dir)) + "\n## Figures\n" + "".join(
        f"\n![{k}](figures/{k}.png)\n" for k in figures)
    for key, fig in figures.items():
        if logger is not None:
            logger.experiment.add_figure(f"report/{key}", fig, close=False)
        save_bytes(png_bytes(fig), run_dir / "figures" / f"{key}.png")
    return save_bytes(text.encode(), run_dir / "results.md")


def certified_rates(run_dir: Path) -> dict[str, float]:
    """Method -> the share of the evaluation states in certified cells (the certified S_r), from the run's own
    ``verification.json`` or ``certified/<method>/verification.json`` (``benchmarks/certify_runs.sh``)."""
    out = {}
    for path in [run_dir / "verification.json", *sorted(run_dir.glob("certified/*/verification.json"))]:
        if not path.is_file():
            continue
        try:
            controllers = load_json(path)["controllers"]
        except (ArtefactError, KeyError, TypeError) as e:  # a broken verification file must not hide the results
            log.warning("skipped %s: %s", path, e)
            continue
        for name, res in controllers.items():
            if "evaluation_states_certified" in res.get("certified", {}):
                out[name] = res["certified"]["evaluation_states_certified"]
    return out


def aggregate(root: Path) -> tuple[dict, list[str]]:
    """Every ``results.json`` under ``root`` grouped by system: per method and setting, the per-seed values (with
    the certified S_r as the setting ``certified``, None where a run has none); and the files that could not be
    read (skipped, with a warning)."""
    table: dict = {}
    skipped: list[str] = []
    for path in sorted(root.rglob("results.json")):
        try:
            r = load_json(path)
        except ArtefactError as e:  # one broken run must not hide the others
            log.warning("skipped: %s", e)
            skipped.append(str(path))
            continue
        sys_entry = table.setdefault(r["system"], {"seeds": [], "methods": {}, "attacks": r["attacks"]})
        sys_entry["seeds"].append(r["seed"])
        certified = certified_rates(path.parent)
        for name, entry in r["methods"].items():
            m = sys_entry["methods"].setdefault(name, {})
            m.setdefault("certified", {}).setdefault("safe_rate", []).append(certified.get(name))
            for setting, metrics in entry.items():
                values = metrics if setting == "lipschitz" else {k: v for k, v in metrics.items()
                                                                  if k in ("safe_rate", "energy", "energy_normalised")}
                for k, v in values.items():
                    m.setdefault(setting, {}).setdefault(k, []).append(v)
    return table, skipped


def _mean_std(values: list) -> tuple[float, float] | None:
    vals = [v for v in values if v is not None]
    if not vals:
        return None
    t = torch.tensor(vals, dtype=torch.float64)
    return t.mean().item(), (t.std(unbiased=True).item() if len(vals) > 1 else 0.0)


def _cell(values: list, scale: float = 1.0, fmt: str = ".1f") -> str:
    ms = _mean_std(values)
    if ms is None:
        return "-"
    if len([v for v in values if v is not None]) == 1:
        return f"{ms[0] * scale:{fmt}}"
    return f"{ms[0] * scale:{fmt}} ± {ms[1] * scale:{fmt}}"


def aggregate_markdown_csv(table: dict) -> tuple[str, str]:
    """Mean ± std over seeds (and the per-seed values in the CSV) of S_r, e and L, clean and per attack."""
    md, rows = [], ["system,method,setting,metric,mean,std,per_seed"]
    for system, t in table.items():
        methods = _order(t["methods"])
        any_clean = t["methods"][methods[0]]["clean"]
        ek = "energy_normalised" if "energy_normalised" in any_clean else "energy"
        md.append(f"\n### {system} (seeds {sorted(t['seeds'])}, mean ± std)\n\n")
        md.append("| | " + " | ".join(_label(m) for m in methods) + " |\n|---|" + "---|" * len(methods) + "\n")
        md.append("| S_r (%) | " + " | ".join(_cell(t["methods"][m]["clean"]["safe_rate"], 100) for m in methods) + " |\n")
        if any(v is not None for m in methods for v in t["methods"][m]["certified"]["safe_rate"]):
            md.append("| S_r certified (%): evaluation states in certified cells | " + " | ".join(
                _cell(t["methods"][m]["certified"]["safe_rate"], 100) for m in methods) + " |\n")
        md.append(f"| e{' (/ unit)' if ek != 'energy' else ''} | "
                  + " | ".join(_cell(t["methods"][m]["clean"][ek]) for m in methods) + " |\n")
        md.append("| L (physical) | " + " | ".join(_cell(t["methods"][m]["lipschitz"]["spectral_product"])
                                               for m in methods) + " |\n")
        md.append("| L / u_max (the paper's unit) | " + " | ".join(
            _cell(t["methods"][m]["lipschitz"].get("spectral_product_normalised", []), 1.0, ".2f")
            for m in methods) + " |\n")
        md.append("\nS_r (%) under attack:\n\n| method | " + " | ".join(t["attacks"]) + " |\n|---|"
                  + "---|" * len(t["attacks"]) + "\n")
        for m in methods:
            md.append(f"| {_label(m)} | " + " | ".join(_cell(t["methods"][m][a]["safe_rate"], 100)
                                                     for a in t["attacks"]) + " |\n")
        for m in methods:
            for setting, metrics in t["methods"][m].items():
                for k, v in metrics.items():
                    if all(x is None for x in v):  # a setting no run has (the certified S_r, unless computed)
                        continue
                    ms = _mean_std(v)
                    per_seed = ";".join("" if x is None else f"{x:.6g}" for x in v)
                    rows.append(f"{system},{m},{setting},{k},{'' if ms is None else f'{ms[0]:.6g}'},"
                                f"{'' if ms is None else f'{ms[1]:.6g}'},{per_seed}")
    return "".join(md), "\n".join(rows) + "\n"


VERIFY_FIELDS = [
    ("lipschitz", "spectral_product", "L spectral product", ".1f"),
    ("lipschitz", "certified_local_X0", "L certified on X0", ".1f"),
    ("lipschitz", "sampled_lower_X0", "L sampled on X0", ".1f"),
    ("bernstein", "epsilon", "Bernstein eps", ".3f"),
    ("bernstein", "partitions", "Bernstein partitions", ".0f"),
    ("bernstein", "time_s", "Bernstein time (s)", ".2f"),
    ("reach", "time_s", "reach time (s)", ".2f"),
    ("reach", "partitions", "reach partitions", ".0f"),
    ("invariant", "area_fraction_of_X", "invariant area / X", ".3f"),
    ("invariant", "time_s", "invariant time (s)", ".2f"),
    ("certified", "certified_fraction_of_X0", "certified fraction of X0", ".3f"),
    ("certified", "evaluation_states_certified", "evaluation states certified", ".3f"),
    ("certified", "falsified_fraction_of_X0", "falsified fraction of X0", ".3f"),
    ("certified", "time_s", "certified time (s)", ".1f"),
]


def verification_markdown(root: Path) -> str:
    """Mean ± std over seeds of every verifier's figures, per system and student; verdicts listed per seed."""
    table: dict = {}
    for path in sorted(root.rglob("verification.json")):
        v = load_json(path)
        for name, res in v["controllers"].items():
            entry = table.setdefault(v["system"], {}).setdefault(name, {"seeds": [], "verdicts": [], "tight": []})
            if v["seed"] not in entry["seeds"]:  # a run's extra verification files (certified/) add no seed
                entry["seeds"].append(v["seed"])
            if "reach" in res:
                entry["verdicts"].append(res["reach"]["verdict"])
                entry["tight"].append(max(res["reach"]["tightness_final_width_over_simulated"]))
            for group, key, label, _ in VERIFY_FIELDS:
                entry.setdefault(label, []).append(res.get(group, {}).get(key))
    out = []
    for system, students in table.items():
        names = list(students)
        seeds = sorted(students[names[0]]["seeds"])
        out.append(f"\n### {system} (seeds {seeds}, mean ± std)\n\n| | " + " | ".join(_label(n) for n in names)
                   + " |\n|---|" + "---|" * len(names) + "\n")
        for _, _, label, fmt in VERIFY_FIELDS:
            out.append(f"| {label} | " + " | ".join(_cell(students[n][label], 1.0, fmt) for n in names) + " |\n")
        out.append("| reach verdicts | " + " | ".join(", ".join(students[n]["verdicts"]) for n in names) + " |\n")
        out.append("| reach tightness (max over dims) | "
                   + " | ".join(_cell(students[n]["tight"], 1.0, ".2f") for n in names) + " |\n")
    return "".join(out)


def main() -> None:
    parser = argparse.ArgumentParser(
        description="Aggregate every results.json under PATH (a run or multirun dir) into summary.md / summary.csv")
    parser.add_argument("path", type=Path)
    args = parser.parse_args()
    table, skipped = aggregate(args.path)
    if not table:
        raise SystemExit(f"no readable results.json under {args.path}" + (f" (skipped {skipped})" if skipped else ""))
    md, csv = aggregate_markdown_csv(table)
    verification = verification_markdown(args.path)
    if verification:
        md += "\n## Verification\n" + verification
    save_bytes(md.encode(), args.path / "summary.md")
    save_bytes(csv.encode(), args.path / "summary.csv")
    print(md)
    if skipped:
        print(f"warning: skipped {len(skipped)} unreadable results.json: {', '.join(skipped)}", file=sys.stderr)
        raise SystemExit(1)


if __name__ == "__main__":
    main()
