"""The report's figures that re-run simulations from the evaluation states: the paper's Fig. 3 (control under
attack), Fig. 4 (safe regions) and phase portraits."""

from __future__ import annotations

import torch

from cocktail.attacks import AttackedController, make_attack
from cocktail.methods import label as _label
from cocktail.metrics import Scorer, as_policy
from cocktail.plots import control_signals, maps, phase_portrait, slice_grid
from cocktail.rollout import alive_mask, simulate, trajectory_metrics
from cocktail.systems import ControlSystem, make_plant


def figure_attack_control(plant: ControlSystem, one: ControlSystem, states: torch.Tensor, methods: dict, attack_cfg,
                          attack_name: str, eps: float, seed: int, system_name: str):
    """Fig. 3 of the paper: the normalised control signal u(t)/u_max under attack, kappa_D against kappa*, from one
    state (simulated by ``one``, the plant with a batch of one)."""
    names = [n for n in ("kappa_D", "kappa_star") if n in methods]
    # the first evaluation state from which both students are safe without attack: the same for both
    both_safe = torch.ones(len(states), dtype=torch.bool)
    for name in names:
        both_safe &= trajectory_metrics(simulate(plant, as_policy(methods[name]), states))["safe"]
    index = int(both_safe.nonzero()[0]) if both_safe.any() else 0
    signals = {}
    for name in names:
        attack = make_attack(attack_cfg, eps, one, seed=seed)
        traj = simulate(one, as_policy(AttackedController(methods[name], attack)), states[index:index + 1])
        signals[_label(name)] = (traj["next", "u"][0, :, 0] / one.u_high[0])[alive_mask(traj)[0]]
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


def run_figures(cfg, methods: dict, states: torch.Tensor) -> dict:
    """Every figure of a run's report, by name: Fig. 3 under FGSM (if it is evaluated), Fig. 4 for two experts, A_S,
    A_W and kappa*, and the phase portraits of kappa* and A_W."""
    plant = make_plant(cfg.system, cfg.reward, len(states), int(cfg.seed))
    names = list(cfg.system.state_names)
    figures = {}
    if "fgsm" in cfg.attack:
        one = make_plant(cfg.system, cfg.reward, 1, int(cfg.seed))
        figures["attack_control"] = figure_attack_control(plant, one, states, methods, cfg.attack.fgsm, "fgsm", 0.1,
                                                          int(cfg.seed), cfg.system.name)
    regions = [n for n in methods if n.startswith("expert:")][:2] + [n for n in ("A_S", "A_W", "kappa_star")
                                                                      if n in methods]
    figures["safe_regions"] = figure_safe_regions(cfg.system, cfg.reward, methods, regions, names, int(cfg.seed),
                                                  cells=int(cfg.report.region_cells))
    for name in ("kappa_star", "A_W"):
        if name in methods:
            figures[f"phase_{name}"] = figure_phase_portrait(plant, states, methods[name], name, names,
                                                             cfg.system.name)
    return figures
