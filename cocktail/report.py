"""Reports: the paper's tables and figures from ``results.json``.

``python -m cocktail.report RUN_DIR`` (re)writes ``results.md`` and ``figures/`` for one run dir.
"""

from __future__ import annotations

import argparse
import io
import logging
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402
from omegaconf import DictConfig  # noqa: E402

from cocktail.attacks import AttackedController, make_attack  # noqa: E402
from cocktail.evaluation import as_policy, evaluation_states  # noqa: E402
from cocktail.io import load_json, save_bytes  # noqa: E402
from cocktail.rollout import alive_mask, simulate, trajectory_metrics  # noqa: E402
from cocktail.systems import ControlSystem  # noqa: E402

log = logging.getLogger(__name__)
ORDER = ["A_S", "A_W", "kappa_D", "kappa_star"]
LABEL = {"A_S": "A_S", "A_W": "A_W", "kappa_D": "κ_D", "kappa_star": "κ*"}


def _label(name: str) -> str:
    return LABEL.get(name, name.replace("expert:", ""))


def _methods(results: dict) -> list[str]:
    names = list(results["methods"])
    return [n for n in names if n.startswith("expert:")] + [n for n in ORDER if n in names]


def _num(v, fmt: str) -> str:
    return "-" if v is None else format(v, fmt)


def energy_key(results: dict) -> str:
    any_clean = next(iter(results["methods"].values()))["clean"]
    return "energy_normalised" if "energy_normalised" in any_clean else "energy"


def markdown(results: dict) -> str:
    """Table I (S_r, e, L of every method), Table II (kappa_D vs kappa* under attack), and every setting."""
    methods, ek = _methods(results), energy_key(results)
    unit = " (/ unit)" if ek == "energy_normalised" else ""
    head = "| | " + " | ".join(_label(m) for m in methods) + " |\n|---|" + "---|" * len(methods) + "\n"
    rows = {
        "S_r (%)": [_num(100 * results["methods"][m]["clean"]["safe_rate"], ".1f") for m in methods],
        f"e{unit}": [_num(results["methods"][m]["clean"][ek], ".1f") for m in methods],
        "L (spectral product)": [_num(results["methods"][m]["lipschitz"]["spectral_product"], ".1f") for m in methods],
        "L (sampled lower bound)": [_num(results["methods"][m]["lipschitz"]["sampled_lower"], ".1f") for m in methods],
    }
    out = [f"# Results: {results['system']}, seed {results['seed']}\n",
           f"{results['eval']['num_initial_states']} initial states (evaluation seed {results['eval']['seed']}); "
           f"energy e is the mean over safe trajectories of sum_t |u(t)|{unit}.\n",
           "## Table I: clean\n", head + "".join(f"| {k} | " + " | ".join(v) + " |\n" for k, v in rows.items())]
    attacks = results["attacks"]
    pair = [m for m in ("kappa_D", "kappa_star") if m in results["methods"]]
    if pair and attacks:
        out.append("\n## Table II: κ_D against κ* under attack and noise (S_r % / e)\n")
        out.append("| setting | " + " | ".join(_label(m) for m in pair) + " |\n|---|" + "---|" * len(pair) + "\n")
        for a in attacks:
            cells = [f"{_num(100 * results['methods'][m][a]['safe_rate'], '.1f')} / "
                     f"{_num(results['methods'][m][a][ek], '.1f')}" for m in pair]
            out.append(f"| {a} | " + " | ".join(cells) + " |\n")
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


def figure_attack_control(cfg: DictConfig, methods: dict, attack_name: str = "fgsm", eps: float = 0.1):
    """Fig. 3 of the paper: the normalised control signal u(t)/u_max under attack, kappa_D against kappa*."""
    plant = ControlSystem(cfg.system, batch_size=cfg.eval.num_initial_states, reward=cfg.reward, seed=cfg.seed)
    states = evaluation_states(plant, cfg)
    fig, ax = plt.subplots(figsize=(7, 3))
    for name in ("kappa_D", "kappa_star"):
        if name not in methods or attack_name not in cfg.attack:
            continue
        attack = make_attack(cfg.attack[attack_name], eps, plant, seed=cfg.seed)
        traj = simulate(plant, as_policy(AttackedController(methods[name], attack)), states)
        index = 0  # the first evaluation state, the same for both controllers
        u = traj["next", "u"][index, :, 0] / plant.u_high[0]
        u = u[alive_mask(traj)[index]]
        ax.plot(u.numpy(), label=_label(name))
    ax.set_xlabel("step t")
    ax.set_ylabel("u(t) / u_max")
    ax.set_title(f"{cfg.system.name}: control under {attack_name}@{eps:g}")
    ax.legend()
    return fig


def figure_phase_portrait(cfg: DictConfig, controller, name: str, max_lines: int = 60):
    """Trajectories from the evaluation set in the first two state dimensions; initial states marked safe/unsafe."""
    plant = ControlSystem(cfg.system, batch_size=cfg.eval.num_initial_states, reward=cfg.reward, seed=cfg.seed)
    states = evaluation_states(plant, cfg)
    traj = simulate(plant, as_policy(controller), states)
    safe = trajectory_metrics(traj)["safe"]
    alive = alive_mask(traj)
    fig, ax = plt.subplots(figsize=(5, 5))
    for i in range(min(max_lines, len(states))):
        path = traj["next", "state"][i][alive[i]]
        ax.plot(path[:, 0].numpy(), path[:, 1].numpy(), lw=0.6, color="tab:green" if safe[i] else "tab:red", alpha=0.6)
    ax.scatter(states[safe, 0], states[safe, 1], s=6, c="tab:green", label="safe initial state")
    ax.scatter(states[~safe, 0], states[~safe, 1], s=10, c="tab:red", marker="x", label="unsafe initial state")
    lo, hi = plant.safe_low[:2], plant.safe_high[:2]
    if torch.isfinite(lo).all() and torch.isfinite(hi).all():
        ax.add_patch(plt.Rectangle(lo.tolist(), *(hi - lo).tolist(), fill=False, ls="--", color="k", label="X"))
    names = list(cfg.system.state_names)
    ax.set_xlabel(names[0])
    ax.set_ylabel(names[1])
    ax.set_title(f"{cfg.system.name}: {_label(name)}, S_r {100 * safe.float().mean():.1f}%")
    ax.legend(loc="upper right", fontsize=7)
    return fig


def write_report(cfg: DictConfig, run_dir: Path, methods: dict, logger=None) -> Path:
    """results.md and figures/*.png into the run dir (and the figures into TensorBoard)."""
    results = load_json(run_dir / "results.json")
    figures = {"attack_control": figure_attack_control(cfg, methods)}
    for name in ("kappa_star", "A_W"):
        if name in methods:
            figures[f"phase_{name}"] = figure_phase_portrait(cfg, methods[name], name)
    text = markdown(results) + "\n## Figures\n" + "".join(
        f"\n![{k}](figures/{k}.png)\n" for k in figures)
    for key, fig in figures.items():
        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
        save_bytes(buf.getvalue(), run_dir / "figures" / f"{key}.png")
        if logger is not None:
            logger.experiment.add_figure(f"report/{key}", fig)  # closes the figure
        plt.close(fig)
    return save_bytes(text.encode(), run_dir / "results.md")


def main() -> None:
    parser = argparse.ArgumentParser(description="Rewrite results.md from a run dir's results.json")
    parser.add_argument("run_dir", type=Path)
    args = parser.parse_args()
    print(markdown(load_json(args.run_dir / "results.json")))


if __name__ == "__main__":
    main()
