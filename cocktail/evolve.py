"""Refinement without gradients, for plants no gradient flows through (a Gymnasium env, a non-differentiable plant).

CMA-ES (the ``cma`` package, separable: a diagonal covariance, linear in the number of weights) searches kappa*'s
weights. Every candidate of a generation is rolled out through the plant's own batched step in one batch, from the
same training states and disturbances (common random numbers: candidates are compared on equal terms); the cost is
the share of the horizon each trajectory spends outside X plus a small energy term, and, with ``es.attack``, the same
share from the same states with every candidate's observation under that attack (an output-deviation attack needs
only the candidate's own input gradient, which a network has on any plant). As the gradient refine does,
every ``eval_every`` generations the distribution's mean is offered to the selection on the validation states
(:class:`~cocktail.trainer.TrainLoop`), the start among the candidates: nothing less safe than the distilled kappa*
comes back. With ``robust`` (the refine stage's test: not less safe under attack than kappa_D on validation, as the
distillation's rule asks of kappa*), the chosen mean must also pass it: without ``es.attack`` the cost sees no
attack, so nothing else would stop it trading robustness for clean safety, and with it the cost sees one attack at
one budget where the test asks every one at every budget. A mean it refuses leaves the selection, which chooses
again, up to ``es.guard_tries`` means (each test simulates every attack on the validation states), then the start.
A killed run restarts the stage (the strategy's state is not a tensors-only checkpoint).
"""

from __future__ import annotations

import copy
import logging
import time
from typing import Callable

import numpy as np
import torch
from torch import nn
from torch.func import functional_call
from torch.nn.utils import parameters_to_vector, vector_to_parameters

from cocktail.attacks import Attack
from cocktail.metrics import Selection
from cocktail.systems import ControlSystem
from cocktail.trainer import TrainLoop

log = logging.getLogger("cocktail")


def with_weights(base: nn.Module, flat: torch.Tensor) -> nn.Module:
    """A copy of ``base`` with its parameters set from the vector ``flat``."""
    out = copy.deepcopy(base)
    vector_to_parameters(flat.to(parameters_to_vector(base.parameters()).dtype), out.parameters())
    return out.eval()


class Population(nn.Module):
    """The K weight vectors ``candidates`` ([K, P]) of ``base``'s architecture as one controller on K equal blocks of
    rows, block k read by candidate k (one vmapped call): an attack's input gradient reaches each candidate's own
    network."""

    def __init__(self, base: nn.Module, candidates: torch.Tensor):
        super().__init__()
        self.K = len(candidates)
        names = [name for name, _ in base.named_parameters()]
        shapes = [p.shape for _, p in base.named_parameters()]
        chunks = torch.split(candidates.float(), [int(np.prod(s)) for s in shapes], dim=-1)
        self.params = {name: c.reshape(self.K, *shape) for name, c, shape in zip(names, chunks, shapes, strict=True)}
        self.act = torch.vmap(lambda p, obs: functional_call(base, p, (obs,)))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.act(self.params, obs.reshape(self.K, -1, obs.shape[-1])).reshape(obs.shape[0], -1)


def population_cost(base: nn.Module, candidates: torch.Tensor, plant: ControlSystem, s0: torch.Tensor,
                    noise: torch.Tensor, energy_weight: float, attack: Attack | None = None,
                    attack_weight: float = 0.0) -> torch.Tensor:
    """The cost of each of the ``candidates`` (weight vectors [K, P] of ``base``'s architecture) from the states
    ``s0`` [B, n] under the disturbances ``noise`` [T, B, n]: the mean over the states of the share of the horizon
    spent outside X, plus ``energy_weight`` x the energy until then / (T u_max); with ``attack`` (one budget), plus
    ``attack_weight`` x the same cost from the same states and disturbances with the observations under it. All
    trajectories step together; one that has left X stays where it left."""
    K, B = len(candidates), len(s0)
    blocks = 1 if attack is None else 2  # per candidate: its clean block, then its attacked one
    policy = Population(base, candidates)
    states = s0.repeat(K * blocks, 1)
    alive = torch.ones(len(states), dtype=torch.bool)
    inside, energy = torch.zeros(len(states)), torch.zeros(len(states))
    for t in range(len(noise)):
        obs = plant.observe(states)
        if attack is not None:
            obs = obs.reshape(K, blocks, B, -1)
            attacked = obs[:, 1].reshape(K * B, -1)
            attacked = attacked + attack.perturb(policy, attacked)
            obs = torch.stack([obs[:, 0], attacked.reshape(K, B, -1)], 1).reshape(K * blocks * B, -1)
        with torch.no_grad():
            u = plant.clip_control(policy(obs))
        energy += alive * u.abs().sum(-1)
        nxt = plant.next_state(states, u, noise[t].repeat(K * blocks, 1), step=t)
        states = torch.where(alive[:, None], nxt, states)
        alive &= plant.in_safe_set(states)[:, 0]
        inside += alive
    horizon = len(noise)
    cost = (1 - inside / horizon + energy_weight * energy / (horizon * plant.u_scale)).reshape(K, blocks, B).mean(-1)
    return cost[:, 0] if attack is None else cost[:, 0] + attack_weight * cost[:, 1]


def train_without_gradients(controller: nn.Module, plant: ControlSystem, es, select, tag: str = "refine_es",
                            logger=None, progress: bool = False,
                            robust: Callable[[nn.Module], bool] | None = None,
                            attack: Attack | None = None) -> tuple[nn.Module, dict]:
    """CMA-ES from ``controller``'s weights (``es`` is a :class:`~cocktail.config.GradientFreeConfig`); ``select``
    scores a controller on validation, ``robust`` (optional) vets the chosen one; ``attack`` (``es.attack`` built at
    ``es.attack_eps``), if given, is what the cost's attacked rollouts face. Returns the chosen controller (the
    start, if no mean beat it or the chosen one failed ``robust``) and its card."""
    import cma  # only where a plant gives no gradient

    base = copy.deepcopy(controller).eval()
    x0 = parameters_to_vector(base.parameters()).detach().double()
    sigma = es.sigma * float(x0.square().mean().sqrt())
    # cma's seed 0 means "from the clock"
    strategy = cma.CMAEvolutionStrategy(x0.numpy(), sigma, {"seed": int(es.seed) + 1, "popsize": int(es.population),
                                                            "CMA_diagonal": True, "verbose": -9})
    g = torch.Generator().manual_seed(int(es.seed))
    loop = TrainLoop(tag, es.generations, es.eval_every, logger=logger, progress=progress, history_key="generation")
    loop.offer("start", 0, select(base), x0)

    def step(it: int) -> None:
        xs = strategy.ask()
        s0 = plant.init.sample(es.states, g)
        noise = (2 * torch.rand((plant.horizon, es.states, plant.state_dim), generator=g) - 1) * plant.disturbance
        cost = population_cost(base, torch.from_numpy(np.stack(xs)), plant, s0, noise, es.energy_weight,
                               attack, es.attack_weight)
        strategy.tell(xs, cost.double().tolist())
        loop.held.log_scalar(f"{tag}/cost", float(cost.min()), step=it)

    def evaluate(at: int) -> None:
        mean = torch.from_numpy(np.array(strategy.mean, dtype=np.float64))
        loop.offer(f"generation {at}", at, select(with_weights(base, mean)), mean)

    seconds = loop.run(step, evaluate)
    # the test asks the chosen mean; a refused one leaves the selection, which chooses again, up to es.guard_tries
    # means in all, then the start
    selection, refused, checked = Selection(dict(loop.selection.kept)), [], time.perf_counter()
    selected, best, flat = selection.chosen
    while selected != "start" and robust is not None and not robust(with_weights(base, flat)):
        refused.append(selected)
        del selection.kept[selected]
        if len(refused) == es.guard_tries:  # no more tests: only the start is left to choose
            selection.kept = {"start": selection.kept["start"]}
        selected, best, flat = selection.chosen
    card = {"selected": selected, "best": best, "history": loop.history, "wall_time_s": seconds,
            "seconds": loop.seconds, "generations": int(es.generations), "population": int(es.population),
            "rollouts": int(es.generations) * int(es.population) * int(es.states),
            "refused_less_robust": refused, "robustness_check_s": time.perf_counter() - checked,
            "cost_attack": None if attack is None else {"attack": es.attack, "eps": float(es.attack_eps),
                                                        "weight": float(es.attack_weight)}}
    return with_weights(base, flat), card
