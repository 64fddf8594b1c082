"""Closed-loop metrics of a controller on a fixed set of initial states: safe rate S_r, energy e, return.

* :func:`evaluation_states`: the reported evaluation set (``eval.seed``), read by the evaluate stage alone;
* :func:`validation_states`: the set every model selection is made on (``eval.validation_seed``);
* :class:`Scorer`: S_r (with its Wilson interval), e and the return of any controller on given initial states,
  with common random numbers (the plant's disturbance is re-seeded for every controller).

Example:
    >>> import torch
    >>> from cocktail.config import SystemConfig, Box
    >>> sys_cfg = SystemConfig(name="line", dynamics="cocktail.systems.oscillator.dynamics", state_names=["a", "b"],
    ...     tau=0.05, horizon=5, safe=Box([-2.0, -2.0], [2.0, 2.0]), init=Box([-1.0, -1.0], [1.0, 1.0]),
    ...     control=Box([-1.0], [1.0]), disturbance=[0.0, 0.0])
    >>> scorer = Scorer(sys_cfg, None, torch.zeros(4, 2))
    >>> scorer(lambda s: torch.zeros(len(s), 1))["safe_rate"]
    1.0
"""

from __future__ import annotations

import math

import torch
from tensordict.nn import TensorDictModule
from torch import nn

from cocktail.keys import KEYS
from cocktail.rollout import simulate, summarize, trajectory_metrics
from cocktail.systems import ControlSystem, make_plant, sample_box


def evaluation_states(plant: ControlSystem, eval_cfg) -> torch.Tensor:
    """The fixed evaluation set: ``eval.num_initial_states`` points of X0, seeded by ``eval.seed``.

    It depends only on the plant and ``eval``, never on the run seed, so every method and every seed is
    evaluated from the same initial states.
    """
    g = torch.Generator().manual_seed(eval_cfg.seed)
    return sample_box(plant.init_low, plant.init_high, eval_cfg.num_initial_states, g)


def validation_states(plant: ControlSystem, eval_cfg) -> torch.Tensor:
    """The validation set: ``eval.num_validation_states`` points of X0 drawn with ``eval.validation_seed``."""
    g = torch.Generator().manual_seed(eval_cfg.validation_seed)
    return sample_box(plant.init_low, plant.init_high, eval_cfg.num_validation_states, g)


def as_policy(controller: nn.Module) -> TensorDictModule:
    """A state-feedback controller as a TorchRL policy: ``observation -> action``."""
    return TensorDictModule(controller, in_keys=[KEYS.observation], out_keys=[KEYS.action])


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95% Wilson score interval of a binomial proportion."""
    if n == 0:
        return (float("nan"), float("nan"))
    p = successes / n
    denom = 1 + z**2 / n
    centre = (p + z**2 / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z**2 / (4 * n**2)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


def choose(candidates: dict[str, dict]) -> str:
    """The one model-selection rule. Candidates whose validation safe rate is within the slack of the best one's
    (``slack`` in their metrics: ``eval.same_safety_states`` validation states, as a rate) count as equally safe, and
    among them the one with the least energy wins; ties keep the earlier candidate, NaN energy (nothing safe) loses.
    So a 9x-energy expert no longer wins by one or two validation states out of 500.

    Example:
        >>> choose({"a": {"safe_rate": 0.99, "energy": 600.0, "slack": 0.004},
        ...         "b": {"safe_rate": 0.988, "energy": 65.0, "slack": 0.004},
        ...         "c": {"safe_rate": 0.98, "energy": 10.0, "slack": 0.004}})
        'b'
    """
    order = {name: i for i, name in enumerate(candidates)}
    same = equally_safe(candidates)
    return min(same, key=lambda n: (math.isnan(candidates[n]["energy"]), 0.0 if math.isnan(candidates[n]["energy"])
                                    else candidates[n]["energy"], order[n]))


def equally_safe(candidates: dict[str, dict]) -> list[str]:
    """The candidates whose safe rate is within the slack of the best one's (in their order)."""
    best = max(m["safe_rate"] for m in candidates.values())
    slack = max(m.get("slack", 0.0) for m in candidates.values())
    return [n for n, m in candidates.items() if m["safe_rate"] >= best - slack - 1e-9]


class Selection:
    """:func:`choose` over candidates offered one at a time (a trainer's iterates), keeping only those that can still
    be chosen (within the slack of the best so far) with their payload (weights). Its :attr:`kept` is what a
    checkpoint saves.

    Example:
        >>> sel = Selection()
        >>> sel.offer("it 0", {"safe_rate": 0.9, "energy": 5.0}, "w0"), sel.offer("it 1", {"safe_rate": 0.95,
        ...     "energy": 9.0}, "w1")
        (True, True)
        >>> sel.chosen
        ('it 1', {'safe_rate': 0.95, 'energy': 9.0}, 'w1')
    """

    def __init__(self, kept: dict | None = None):
        self.kept: dict[str, tuple[dict, object]] = dict(kept or {})

    def offer(self, name: str, metrics: dict, payload=None) -> bool:
        """Add a candidate; returns whether the chosen one changed (its payload is then the one to save)."""
        before = self.chosen[0] if self.kept else None
        self.kept[name] = (metrics, payload)
        same = equally_safe({n: m for n, (m, _) in self.kept.items()})  # the others can never be chosen again
        self.kept = {n: self.kept[n] for n in same}
        return self.chosen[0] != before

    @property
    def chosen(self) -> tuple[str, dict, object]:
        name = choose({n: m for n, (m, _) in self.kept.items()})
        return name, *self.kept[name]


class Scorer:
    """S_r with its Wilson interval, e (mean over safe trajectories of sum_t |u(t)|_1) and the mean return of a
    controller from ``states``; the disturbance is drawn with ``seed`` afresh for every controller."""

    def __init__(self, system, reward, states: torch.Tensor, seed: int = 0, same_safety_states: int = 0):
        self.states, self.seed = states, int(seed)
        self.slack = same_safety_states / len(states)  # :func:`choose`'s slack, carried by every metrics dict
        self.system, self.reward = system, reward
        self.energy_unit = system.energy_unit
        self._block_plants: dict[int, ControlSystem] = {}
        self.plant = self._plant(1)

    def per_trajectory(self, controller: nn.Module, blocks: int = 1) -> dict[str, torch.Tensor]:
        """Per-trajectory metrics from ``states``; with ``blocks=k``, of ``controller`` on the states repeated k
        times (``[k * B]``, block-major), every block seeing the same disturbance."""
        plant = self._plant(blocks)
        plant.set_seed(self.seed)
        return trajectory_metrics(simulate(plant, as_policy(controller), self.states.repeat(blocks, 1)))

    def _plant(self, blocks: int) -> ControlSystem:
        if blocks not in self._block_plants:
            self._block_plants[blocks] = make_plant(self.system, self.reward, batch_size=blocks * len(self.states),
                                                    seed=self.seed, noise_blocks=blocks, terminate=False)
        return self._block_plants[blocks]

    def summary(self, per_traj: dict[str, torch.Tensor]) -> dict:
        out = summarize(per_traj)
        out["safe_rate_ci95"] = list(wilson_interval(int(per_traj["safe"].sum()), len(per_traj["safe"])))
        out["slack"] = self.slack
        if self.energy_unit:
            out["energy_normalised"] = out["energy"] / self.energy_unit
        return out

    def __call__(self, controller: nn.Module) -> dict:
        return self.summary(self.per_trajectory(controller))

    def blocks(self, controller: nn.Module, k: int) -> list[dict]:
        """The summary of each of k blocks (see :meth:`per_trajectory`): k settings in one batched simulation."""
        per_traj = self.per_trajectory(controller, blocks=k)
        return [self.summary({key: v.reshape(k, -1)[j] for key, v in per_traj.items()}) for j in range(k)]
