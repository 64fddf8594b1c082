"""Robust distillation of the mixed controller A_W into one small student MLP (kappa_D and kappa*).

A separate trainer, not part of the PPO loop: it reads a TorchRL replay buffer of (state, teacher control) pairs
collected from closed-loop rollouts of A_W, and fits a student with one of these losses (``distill.robust``):

* ``mse``: MSE to the teacher (kappa_D);
* ``fgsm_prob`` (the paper's, kappa*): with probability p a minibatch is replaced by its FGSM perturbation
  ``s + Delta * sign(grad_s MSE(student(s), u))`` (an ascent step on the loss), plus ``lambda * ||q||^2``;
* ``pgd``: k steps of projected sign-gradient ascent from a random start in the Delta-box, plus the L2 term.

``distill.spectral_norm`` builds the student from spectrally normalised layers (each Linear has spectral norm
at most 1, so the product of spectral norms is bounded by construction) as an option beyond the paper.
"""

from __future__ import annotations

import copy
import logging
import time
from typing import Callable

import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDict
from torch import nn
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.record.loggers import Logger

from cocktail.checkpoint import seeded
from cocktail.evaluate import not_less_robust, safe_rates
from cocktail.keys import KEYS
from cocktail.metrics import Selection, as_policy, equally_safe
from cocktail.nets import MLPController, MLPSpec
from cocktail.progress import progress_bar
from cocktail.registry import Registry
from cocktail.rollout import alive_mask, simulate
from cocktail.systems import ControlSystem

log = logging.getLogger(__name__)
# A loss is the inputs a minibatch is fitted on (clean or adversarial) and whether the L2 term is added.
LOSSES = Registry("distillation loss")


class ObservationNoise(nn.Module):
    """``controller(s + delta)``, delta uniform in ``[-scale, scale]`` and fresh at every call."""

    def __init__(self, controller: nn.Module, scale: torch.Tensor, generator: torch.Generator):
        super().__init__()
        self.controller, self.scale, self.generator = controller, scale, generator

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        noise = torch.rand(state.shape, generator=self.generator) * 2 - 1
        return self.controller(state + noise * self.scale)


def perturbation_box(d: DictConfig, plant: ControlSystem) -> torch.Tensor:
    """Delta: ``distill.delta`` if given, else ``distill.delta_frac`` times the attack scale, per dimension."""
    if d.delta is not None:
        return torch.tensor(list(d.delta), dtype=torch.float32)
    return plant.attack_box(d.delta_frac)


def collect_teacher_data(teacher: nn.Module, d: DictConfig, plant: ControlSystem) -> ReplayBuffer:
    """(state, teacher control) pairs along A_W's closed-loop trajectories from sampled initial states.

    With ``distill.noisy_rollouts`` as many rollouts again run with uniform observation noise in the Delta-box,
    so the data also covers the neighbourhood of the nominal trajectories. The label is always the teacher's
    control at the *true* visited state. Only states before a trajectory leaves X are kept. ``plant`` is batched
    over ``d.num_rollouts`` trajectories.
    """
    data = labelled_visits(teacher, teacher, d, plant, torch.Generator().manual_seed(d.seed), dagger_round=0)
    buffer = ReplayBuffer(storage=LazyTensorStorage(len(data)), batch_size=d.batch_size)
    buffer.extend(data)
    return buffer


def labelled_visits(behaviour: nn.Module, teacher: nn.Module, d: DictConfig, plant: ControlSystem,
                    g: torch.Generator, dagger_round: int) -> TensorDict:
    """The states ``behaviour`` visits (clean, and with observation noise if ``d.noisy_rollouts``) before leaving
    X, each labelled with the teacher's control at that true state and with the DAgger round that collected it."""
    behaviours = [behaviour]
    if d.noisy_rollouts:
        behaviours.append(ObservationNoise(behaviour, perturbation_box(d, plant), g))
    states = []
    for b in behaviours:
        traj = simulate(plant, as_policy(b), plant.init.sample(d.num_rollouts, g))
        states.append(traj[KEYS.state][alive_mask(traj)])
    states = torch.cat(states)
    with torch.no_grad():
        return TensorDict({KEYS.state: states, KEYS.u: teacher(plant.observe(states)),
                           "round": torch.full((len(states),), dagger_round, dtype=torch.int64)},
                          batch_size=[len(states)])


def dagger(student: MLPController, teacher: nn.Module, buffer: ReplayBuffer, d: DictConfig, loss: str,
           rollout_plant: ControlSystem, tag: str, logger: Logger | None = None, progress: bool = True,
           select: Callable[[nn.Module], dict] | None = None) -> tuple[MLPController, ReplayBuffer, dict]:
    """On-policy distillation: ``d.dagger_rounds`` times, roll the current student out, label every visited state
    with the teacher, aggregate into the replay buffer and refit for ``d.dagger_steps`` more steps.

    ``buffer`` (round 0, the teacher's own visits) is copied, not changed; the returned buffer holds every round's
    samples with their ``round``. ``rollout_plant`` is batched over ``d.num_rollouts``. With ``select`` (metrics on
    the validation states) the student of every round, the first fit's included, is a candidate, and the one selection
    rule (:func:`cocktail.metrics.choose`) picks the one returned; without it, the last round's.
    """
    candidates = Selection()
    if select is not None:
        candidates.offer("round 0", select(student), copy.deepcopy(student.state_dict()))
    if d.dagger_rounds == 0:
        return student, buffer, {"rounds": [], **({"selected": "round 0"} if select is not None else {})}
    capacity = len(buffer) + d.dagger_rounds * (2 if d.noisy_rollouts else 1) * d.num_rollouts * rollout_plant.horizon
    aggregated = ReplayBuffer(storage=LazyTensorStorage(capacity), batch_size=d.batch_size)
    base = buffer[:]
    if "round" not in base.keys():  # a buffer saved before rounds were recorded: all of it is round 0
        base["round"] = torch.zeros(len(base), dtype=torch.int64)
    aggregated.extend(base)
    g = torch.Generator().manual_seed(d.seed + 1)
    rounds = []
    for r in range(1, d.dagger_rounds + 1):
        visits = labelled_visits(student, teacher, d, rollout_plant, g, dagger_round=r)
        aggregated.extend(visits)
        student, stats = train_student(aggregated, d, rollout_plant, loss, f"{tag} DAgger {r}", logger, progress,
                                       start=student, steps=d.dagger_steps)
        rounds.append({"round": r, "new_pairs": len(visits), "pairs": len(aggregated), **stats})
        if select is not None:
            rounds[-1]["validation"] = metrics = select(student)
            candidates.offer(f"round {r}", metrics, copy.deepcopy(student.state_dict()))
    if select is None:
        return student, aggregated, {"rounds": rounds}
    selected, _, weights = candidates.chosen
    student.load_state_dict(weights)
    return student, aggregated, {"rounds": rounds, "selected": selected}


def distil(buffer: ReplayBuffer, teacher: nn.Module, d: DictConfig, loss: str, tag: str, plant: ControlSystem,
           rollout_plant: ControlSystem, select: Callable[[nn.Module], dict], logger: Logger | None = None):
    """One student: fitted to the buffer with ``loss``, then its DAgger rounds (:func:`dagger`, every round a
    candidate on ``select``'s validation states: a refit on the student's own visits can also lose). Returns it, its
    statistics (``wall_time_s``: the whole of it, every round's rollouts, fit and validation) and the aggregated
    buffer (None without rounds)."""
    start, validating = time.perf_counter(), [0.0]

    def timed_select(candidate: nn.Module) -> dict:
        clock = time.perf_counter()
        metrics = select(candidate)
        validating[0] += time.perf_counter() - clock
        return metrics

    student, stats = train_student(buffer, d, plant, loss, tag, logger)
    student, aggregated, stats["dagger"] = dagger(student, teacher, buffer, d, loss, rollout_plant, tag, logger,
                                                  select=timed_select)
    wall = time.perf_counter() - start
    fits = stats["wall_time_s"] + sum(r["wall_time_s"] for r in stats["dagger"]["rounds"])
    # where the time went (benchmarks/stage_times.py --split): the fits' steps, the validations, DAgger's rollouts
    stats["seconds"] = {"steps": fits, "validation": validating[0], "rollouts": wall - fits - validating[0]}
    stats["wall_time_s"] = wall
    return student, stats, aggregated if d.dagger_rounds else None


def robust_without_loss(buffer: ReplayBuffer, teacher: nn.Module, d: DictConfig, loss: str, kappa_d: MLPController,
                        plant: ControlSystem, rollout_plant: ControlSystem, select: Callable[[nn.Module], dict],
                        logger: Logger | None = None,
                        robustness: Callable[[nn.Module], dict[str, dict]] | None = None):
    """kappa*, never less safe nor less robust than it could be by construction: :func:`distil` with the robust
    ``loss`` at each of ``d.strengths`` in turn (its FGSM probability, budget and L2 weight scaled together), until
    the student is as safe as the teacher on ``select``'s validation states by the one selection rule
    (:func:`cocktail.metrics.equally_safe`) and, with ``robustness`` (budget -> the summary of the least safe attack
    on validation, :func:`cocktail.evaluate.worst_over_attacks`), not shown less safe than ``kappa_d``'s worst case
    at any budget by the same rule. If no strength is both, the strongest student no less robust than ``kappa_d``
    that the rule counts as safe as the safest of them and ``kappa_d`` (strength 0: robustness given up for safety)
    is kept. What each strength gave (S_r, clean and worst) is ``stats["robustness"]``, kappa_D's worst cases
    (:func:`cocktail.evaluate.worst_over_attacks`' summaries) ``stats["kappa_D_worst"]``."""
    teacher_metrics, tried, worst, spent = select(teacher), {}, {}, 0.0
    checks = {"seconds": 0.0}  # the robustness checks' time, apart from the training

    def robustness_of(student: nn.Module) -> dict[str, dict]:
        if robustness is None:
            return {}
        start = time.perf_counter()
        out = robustness(student)
        checks["seconds"] += time.perf_counter() - start
        return out

    floor = robustness_of(kappa_d)
    students = {}  # strength -> (student, stats, aggregated buffer)

    def as_robust(strength: float) -> bool:
        return not_less_robust(worst[strength], floor)

    for strength in d.strengths:
        scaled = OmegaConf.merge(d, {"p": d.p * strength, "l2": d.l2 * strength, "delta_frac": d.delta_frac * strength,
                                     "delta": None if d.delta is None else [x * strength for x in d.delta]})
        tag = "kappa_star" if strength == 1 else f"kappa_star@{strength:g}"  # the curves' names at full strength
        students[strength] = distil(buffer, teacher, scaled, loss, tag, plant, rollout_plant, select, logger)
        spent += students[strength][1]["wall_time_s"]
        tried[strength] = select(students[strength][0])
        worst[strength] = robustness_of(students[strength][0])
        safe = strength in equally_safe({"teacher": teacher_metrics, strength: tried[strength]})
        if safe and as_robust(strength):
            break
        log.info("kappa_star at strength %g: %s on validation (S_r %.4f against the teacher's %.4f; worst under "
                 "attack %s against kappa_D's %s)", strength, "less robust than kappa_D" if safe else
                 "less safe than its teacher", tried[strength]["safe_rate"], teacher_metrics["safe_rate"],
                 safe_rates(worst[strength]), safe_rates(floor))
    else:  # the strongest student no less robust than kappa_D and as safe as the safest of them, kappa_D included
        tried[0.0], worst[0.0] = select(kappa_d), floor
        students[0.0] = (copy.deepcopy(kappa_d), {}, None)
        strength = equally_safe({s: m for s, m in tried.items() if as_robust(s)})[0]
        log.warning("kappa_star: no robust strength kept its teacher's safety and kappa_D's robustness on validation; "
                    "strength %g kept", strength)
    student, stats, aggregated = students[strength]
    tradeoff = {"strength": strength, "teacher_safe_rate": teacher_metrics["safe_rate"],
                "kappa_D_worst": safe_rates(floor),
                "tried": [{"strength": k, "safe_rate": m["safe_rate"], "energy": m["energy"],
                           "worst": safe_rates(worst[k])} for k, m in tried.items()]}
    # kappa_D's worst cases with the states each kept safe: the floor refine holds its kappa* to, not computed again
    # every strength tried, as the stage spent it
    seconds = {k: sum(s[1]["seconds"][k] for s in students.values() if "seconds" in s[1])
               for k in ("steps", "validation", "rollouts")}
    stats = {**stats, "wall_time_s": spent, "seconds": seconds, "robustness_check_s": checks["seconds"],
             "robustness": tradeoff, "kappa_D_worst": floor}
    return student, stats, aggregated


def make_student(d: DictConfig, plant: ControlSystem) -> MLPController:
    spec = MLPSpec(plant.obs_dim, plant.control_dim, list(d.hidden), d.activation, spectral_norm=d.spectral_norm)
    return MLPController(spec)


def fgsm_step(student: nn.Module, s: torch.Tensor, u: torch.Tensor, delta: torch.Tensor) -> torch.Tensor:
    """``s + Delta * sign(grad_s MSE(student(s), u))``: one ascent step that increases the loss."""
    s = s.detach().requires_grad_(True)
    (grad,) = torch.autograd.grad(nn.functional.mse_loss(student(s), u), s)
    return (s + delta * grad.sign()).detach()


def pgd_step(student: nn.Module, s: torch.Tensor, u: torch.Tensor, delta: torch.Tensor, steps: int,
             generator: torch.Generator) -> torch.Tensor:
    """k steps of projected sign-gradient ascent on the MSE from a random start in the Delta-box."""
    offset = (torch.rand(s.shape, generator=generator) * 2 - 1) * delta
    alpha = 2.5 * delta / steps
    for _ in range(steps):
        x = (s + offset).detach().requires_grad_(True)
        (grad,) = torch.autograd.grad(nn.functional.mse_loss(student(x), u), x)
        offset = torch.maximum(torch.minimum(offset + alpha * grad.sign(), delta), -delta)
    return (s + offset).detach()


@LOSSES.register("mse", label="MSE", l2=False)
def clean_inputs(student, s, u, delta, d, generator):
    """MSE to the teacher on the visited states (kappa_D)."""
    return s


@LOSSES.register("fgsm_prob", label="probabilistic FGSM + L2", l2=True)
def fgsm_prob_inputs(student, s, u, delta, d, generator):
    """The paper's: with probability p the minibatch is replaced by its FGSM perturbation, plus lambda ||q||^2."""
    return fgsm_step(student, s, u, delta) if torch.rand((), generator=generator) < d.p else s


@LOSSES.register("pgd", label="PGD + L2", l2=True)
def pgd_inputs(student, s, u, delta, d, generator):
    """k steps of projected sign-gradient ascent from a random start, plus lambda ||q||^2."""
    return pgd_step(student, s, u, delta, d.pgd_steps, generator)


def l2_penalty(student: nn.Module) -> torch.Tensor:
    return sum(p.square().sum() for p in student.parameters())


def train_student(buffer: ReplayBuffer, d: DictConfig, plant: ControlSystem, loss: str, tag: str,
                  logger: Logger | None = None, progress: bool = True, start: MLPController | None = None,
                  steps: int | None = None) -> tuple[MLPController, dict]:
    """Fit a student to the buffer's teacher labels with the registered loss ``loss`` (``mse``, ``fgsm_prob``,
    ``pgd``); ``plant`` gives the dimensions and the attack scale. ``start``: continue from this student (a DAgger
    refit) for ``steps`` steps instead of ``d.steps`` from a fresh one."""
    inputs = LOSSES[loss]
    steps = d.steps if steps is None else steps
    with seeded(d.seed):  # the student's initialisation and the buffer's sampler draw from the global RNG
        student = make_student(d, plant) if start is None else start.train()
        delta = perturbation_box(d, plant)
        optim = torch.optim.Adam(student.parameters(), lr=d.lr)
        scheduler = torch.optim.lr_scheduler.CosineAnnealingLR(optim, T_max=steps, eta_min=0.05 * d.lr)
        g = torch.Generator().manual_seed(d.seed)
        lam = d.l2 if inputs.extra["l2"] else 0.0
        clock = time.perf_counter()
        for step in progress_bar(range(steps), desc=f"distill {tag}", show=progress):
            batch = buffer.sample()
            s, u = plant.observe(batch[KEYS.state]), batch[KEYS.u]
            s = inputs.entry(student, s, u, delta, d, g)
            fit = nn.functional.mse_loss(student(s), u)
            objective = fit + lam * l2_penalty(student) if lam else fit
            optim.zero_grad()
            objective.backward()
            optim.step()
            scheduler.step()
            if logger is not None and step % 200 == 0:
                logger.log_scalar(f"distill/{tag}/mse", fit.item(), step=step)
    with torch.no_grad():
        data = buffer[:]
        mse = nn.functional.mse_loss(student(plant.observe(data[KEYS.state])), data[KEYS.u]).item()
    return student.eval(), {"wall_time_s": time.perf_counter() - clock, "train_mse": mse, "loss": loss,
                            "pairs": len(buffer)}
