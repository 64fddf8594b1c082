"""Training a controller by gradient through the differentiable closed loop (beyond the paper).

The plants are torch functions, so a whole batch of trajectories (initial states x horizon, the disturbance
sampled) is differentiable with respect to the controller's parameters. :func:`train_closed_loop` minimises

    mean over trajectories of  sum_t [ safety(s_t) + lambda * |u_t|_1 / u_max / T ]  (+ teacher and Lipschitz terms)

where ``safety`` is a softplus penalty on the normalised distance past ``(1 - margin)`` of X's half-width, summed
over X's bounded dimensions; the energy weight ``lambda`` is switched on after a safety-first phase. A trajectory
stops contributing (and is frozen, detached) after its first exit from X, exactly as the plant terminates it; with
``exit_weight`` its exit step's penalty is charged again for every step it does not live, so that leaving X early
never costs less than grazing its edge to the end.
With ``adversarial > 0`` a fraction of the iterations trains on a closed-loop FGSM perturbation of the observations:
one sign-gradient step, through the plant, of the safety penalty with respect to every step's observation.

The same trainer gives two methods: ``direct`` (a student trained from scratch, no experts: the frontier baseline)
and the ``refine`` stage (kappa* fine-tuned from its distilled weights, kept near the teacher A_W and under a
Lipschitz budget). Both keep the iterate that the one selection rule (:func:`cocktail.metrics.choose`) picks on the
validation states, and the starting controller is a candidate too, so refinement never returns something worse on validation than it got.
"""

from __future__ import annotations

import contextlib
import copy
import hashlib
import logging
import time
from functools import partial
from pathlib import Path
from typing import Callable

import torch
from omegaconf import OmegaConf
from torch import nn
from torchrl.record.loggers import Logger

from cocktail.checkpoint import Checkpoint, seeded
from cocktail.io import ArtefactError, load_torch, save_torch
from cocktail.systems import ControlSystem
from cocktail.trainer import TrainLoop
from cocktail.verify.bounds import ibp
from cocktail.verify.lipschitz import differentiable_spectral_product
from cocktail.verify.reach import proved_unsaveable

log = logging.getLogger(__name__)
CHECKPOINT_KIND = "cocktail.closed_loop_checkpoint"


class NotDifferentiable(RuntimeError):
    """The plant's dynamics give no usable gradient (a user plant written outside torch, say)."""


def check_differentiable(plant: ControlSystem) -> None:
    """Raise :class:`NotDifferentiable` with the reason if gradients do not flow through ``plant.next_state``."""
    if plant.black_box is not None:
        raise NotDifferentiable(plant.black_box)
    s = plant.init.centre.expand(4, -1).clone()
    u = torch.zeros(4, plant.control_dim, requires_grad=True)
    try:
        nxt = plant.next_state(s, u)
        (grad,) = torch.autograd.grad(nxt.square().sum(), u, allow_unused=True)
    except Exception as e:  # anything the dynamics raise under autograd
        raise NotDifferentiable(f"the dynamics of {plant.cfg.name} cannot be differentiated: {e}") from e
    if grad is None or not torch.isfinite(grad).all():
        raise NotDifferentiable(f"the dynamics of {plant.cfg.name} give no finite gradient with respect to u")


class ClosedLoop:
    """The differentiable closed loop of ``plant``: rollouts, the safety penalty, the energy."""

    def __init__(self, plant: ControlSystem, margin: float, sharpness: float, settle_from: float = 0.75,
                 truncate: int | None = None, exit_weight: float = 0.0):
        self.plant, self.margin, self.sharpness = plant, float(margin), float(sharpness)
        self.exit_weight = float(exit_weight)  # the exit step's penalty, again for each step lost, times this
        self.truncate = truncate  # backpropagate through at most this many steps (None: the whole horizon)
        self.X, self.X0 = plant.safe, plant.init
        self.settle_from = int(settle_from * plant.horizon)

    def penalty(self, s: torch.Tensor) -> torch.Tensor:
        """Smooth penalty on how far each state goes past ``1 - margin`` of X's half-width, ``[B]``, and on how deep
        it goes into each avoid box, from ``margin`` of the box's half-width before its face."""
        d = (s - self.X.centre).abs() / self.X.scale - (1 - self.margin)
        out = (nn.functional.softplus(self.sharpness * d) / self.sharpness * self.X.bounded).sum(-1)
        low, high = self.plant.avoid_low, self.plant.avoid_high
        if len(low):
            half = (high - low) / 2
            scale = torch.where(half.isfinite(), half, 1.0)  # a side open to infinity: depth in the state's units
            x = s.unsqueeze(-2)  # [..., 1, n] against the boxes [k, n]
            depth = (torch.minimum(x - low, high - x) / scale).amin(-1)  # > 0 inside (inside along every dimension)
            out = out + (nn.functional.softplus(self.sharpness * (depth + self.margin)) / self.sharpness).sum(-1)
        return out

    def rollout(self, controller: nn.Module, s0: torch.Tensor, noise: torch.Tensor,
                delta: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Per-trajectory summed penalty, energy and settling ``[B]``; ``noise`` is the disturbance ``[T, B, n]``,
        ``delta`` an optional observation perturbation ``[T, B, n]``. Settling is the mean squared distance from X0's
        centre (in X0's half-widths) over the last quarter of the horizon: a loop that comes to rest there contracts,
        which is what lets a reachable-set proof end in a return box."""
        plant, s = self.plant, s0
        alive = torch.ones(len(s0), dtype=torch.bool)
        steps = []  # (next state, control, alive before the step) per step
        for t in range(noise.shape[0]):  # only what the next step needs is computed in the loop
            if self.truncate and t and t % self.truncate == 0:
                s = s.detach()  # truncated backpropagation: later losses no longer reach the earlier steps
            obs = s if delta is None else s + delta[t]
            u = plant.clip_control(controller(obs))
            nxt = plant.next_state(s, u, noise[t], step=t)
            steps.append((nxt, u, alive))
            alive = alive & plant.in_safe_set(nxt)[..., 0] & torch.isfinite(nxt).all(-1)
            # a trajectory that left X is frozen (detached): it no longer contributes and cannot blow up
            s = torch.where(alive.unsqueeze(-1), nxt, torch.nan_to_num(s.detach()))
        # the terms over the whole horizon at once: a few large ops, not many small ones per step
        nxt, u, live = (torch.stack(x) for x in zip(*steps))
        self.visited = nxt.detach()[live]  # the states the trajectories reached inside X, for relu_instability
        self.safe = alive  # which trajectories stayed in X for the whole horizon
        # steps lost at each trajectory's exit step (0 elsewhere), which exit_weight charges again (module doc: why)
        lost = torch.arange(len(live) - 1, -1, -1).unsqueeze(-1) * (live & ~torch.cat((live[1:], alive[None])))
        live = live.float()
        weight = live + self.exit_weight * lost
        penalty = (weight * torch.nan_to_num(self.penalty(nxt), nan=0.0, posinf=0.0)).sum(0)
        energy = (live * u.abs().sum(-1)).sum(0) / plant.u_scale
        late = slice(self.settle_from, None)
        away = ((nxt[late] - self.X0.centre) / self.X0.half).square().mean(-1)
        settle = (live[late] * torch.nan_to_num(away, nan=0.0, posinf=0.0)).sum(0) / max(len(away), 1)
        return penalty, energy, settle


def train_closed_loop(
    controller: nn.Module, plant: ControlSystem, train, select: Callable[[nn.Module], dict], tag: str,
    teacher: nn.Module | None = None, teacher_states: torch.Tensor | None = None,
    attack_box: torch.Tensor | None = None, lipschitz_budget: float | None = None,
    logger: Logger | None = None, checkpoint: Path | None = None, resume: bool = False, progress: bool = True,
    witnesses: tuple[nn.Module, ...] = (), proof_cache: Path | None = None,
) -> tuple[nn.Module, dict]:
    """Fine-tune (or train from scratch) ``controller`` through the closed loop of ``plant``; see the module doc.

    ``train`` is a :class:`~cocktail.config.ClosedLoopConfig`. ``teacher`` / ``teacher_states``: keep the controller's
    output near the teacher's on those states (weight ``train.teacher_weight``). ``attack_box``: the per-dimension
    bound of the closed-loop FGSM observation perturbation. ``lipschitz_budget``: a soft cap on the spectral
    product. ``select``: metrics on the validation states; the starting controller is candidate 0. ``witnesses``:
    controllers whose safe trajectories spare ``saveable_only``'s proofs (time only: :func:`saveable_states`), and
    ``proof_cache`` a directory where those proofs are kept for the next trainer that draws the same pool.
    Returns the selected controller and a card (``selected`` is ``"start"`` or ``"iteration N"``). The training
    state is saved to ``checkpoint`` at every validation; with ``resume`` an interrupted run continues from it.
    """
    if checkpoint is not None and not resume:
        Checkpoint(checkpoint, CHECKPOINT_KIND).clear()
    with seeded(train.seed):
        return _train(controller, plant, train, select, tag, teacher, teacher_states, attack_box, lipschitz_budget,
                      logger, checkpoint, progress, witnesses, proof_cache)


# the optional terms of the closed-loop loss, as they enter it (the Lipschitz excess squared)
_TERMS = {"teacher_mse": lambda t, v: t.teacher_weight * v, "relu_instability": lambda t, v: t.stability_weight * v,
          "lipschitz_excess": lambda t, v: t.lipschitz_weight * v.square()}


def _apply(loss: torch.Tensor, optim, scheduler, params, grad_clip: float) -> bool:
    """One optimiser step on ``loss``, or none: a diverging step is dropped, never applied (a non-finite loss, or a
    gradient that overflows, backpropagated through a long unstable loop: its norm grows to inf, and clipping makes
    it NaN). Returns whether it was applied."""
    optim.zero_grad()
    norm = torch.tensor(float("nan"))
    if torch.isfinite(loss):
        loss.backward()
        norm = nn.utils.clip_grad_norm_(params, grad_clip)
    if torch.isfinite(norm):
        optim.step()
        scheduler.step()
        return True
    return False


def _saveable_pool(plant, train, controller, g, tag, witnesses, proof_cache) -> tuple[torch.Tensor, float]:
    """The training states of ``saveable_only``: ``train.saveable_pool`` draws from X0 less those proved unsaveable,
    and the seconds the proofs took."""
    start = time.perf_counter()
    drawn = plant.init.sample(train.saveable_pool, g)
    pool = saveable_states(plant, drawn, controller.eval(), *witnesses, cache=proof_cache)
    if not len(pool):
        raise ValueError(f"{tag}: all {len(drawn)} states of the saveable_only pool are proved unsaveable: no "
                         "controller can keep any of them in X, so there is nothing to train on")
    log.info("%s: training on %d of %d states of X0, the rest proved unsaveable", tag, len(pool), len(drawn))
    return pool, time.perf_counter() - start


def _score(controller: nn.Module, select, closed: ClosedLoop, probe: torch.Tensor | None, radius) -> dict:
    """The validation metrics; with ``probe`` (the stability term's validation states), also the ReLUs' instability
    along the trajectories from them, which :func:`~cocktail.metrics.choose` weighs among equally safe, as cheap
    iterates."""
    metrics = select(controller.eval())
    if probe is not None:
        with torch.no_grad():
            closed.rollout(controller, probe, torch.zeros(closed.plant.horizon, *probe.shape))
            metrics["relu_instability"] = relu_instability(controller.net, closed.visited, radius).item()
    return metrics


def _train(controller, plant, train, select, tag, teacher, teacher_states, attack_box, lipschitz_budget, logger,
           checkpoint, progress, witnesses, proof_cache):
    closed = ClosedLoop(plant, train.margin, train.sharpness, truncate=train.truncate, exit_weight=train.exit_weight)
    controller = copy.deepcopy(controller).train()
    trainable = [p for p in controller.parameters() if p.requires_grad]  # a mixture's experts are frozen
    optim = torch.optim.Adam(trainable, lr=train.lr)
    scheduler = torch.optim.lr_scheduler.CosineAnnealingLR(optim, T_max=train.iterations, eta_min=0.1 * train.lr)
    g = torch.Generator().manual_seed(train.seed)
    horizon, n = plant.horizon, plant.state_dim
    stability = train.stability_weight > 0 and any(isinstance(m, nn.ReLU) for m in getattr(controller, "net", ()))
    if train.stability_weight > 0 and not stability:
        log.warning("%s: stability_weight has no effect: the controller is not a network with ReLU layers", tag)
    radius = plant.attack_box(train.stability_frac)
    # the validation states, whose trajectories the selection measures (with the stability term)
    probe = getattr(select, "states", None) if stability else None
    pool, pool_s = _saveable_pool(plant, train, controller, g, tag, witnesses, proof_cache) if train.saveable_only \
        else (None, 0.0)  # saveable_only: the training states come from X0 less its proved-unsaveable states

    score = partial(_score, select=select, closed=closed, probe=probe, radius=radius)
    loop = TrainLoop(tag, train.iterations, train.eval_every,
                     checkpoint=Checkpoint(checkpoint, CHECKPOINT_KIND) if checkpoint is not None else None,
                     state=lambda: {"controller": controller.state_dict(), "optim": optim.state_dict(),
                                    "scheduler": scheduler.state_dict()},
                     load=lambda saved: (controller.load_state_dict(saved["controller"]),
                                         optim.load_state_dict(saved["optim"]),
                                         scheduler.load_state_dict(saved["scheduler"])),
                     generators={"train": g}, logger=logger, progress=progress, patience=train.patience)
    loop.offer("start", 0, score(controller), copy.deepcopy(controller.state_dict()))
    loop.resume()  # an interrupted run continues where it was
    if teacher is not None and teacher_states is not None:
        with torch.no_grad():
            teacher_u = teacher(teacher_states)
    energy_from = int(train.energy_start * train.iterations)
    skipped = 0

    def step(it: int) -> None:
        nonlocal skipped
        controller.train()
        s0 = (plant.init.sample(train.batch_size, g) if pool is None
              else pool[torch.randint(len(pool), (train.batch_size,), generator=g)])
        w = (2 * torch.rand((horizon, train.batch_size, n), generator=g) - 1) * plant.disturbance
        delta = None
        if attack_box is not None and torch.rand((), generator=g) < train.adversarial:
            delta = closed_loop_fgsm(closed, controller, s0, w, attack_box)
        penalty, energy, settle = closed.rollout(controller, s0, w, delta)
        lam = train.energy_weight if it >= energy_from else 0.0
        loss = penalty.mean() + lam * energy.mean() / horizon + train.settle_weight * settle.mean()
        terms = {"safety": penalty.mean().item(), "energy": energy.mean().item(), "settle": settle.mean().item()}
        if teacher is not None and train.teacher_weight > 0:
            idx = torch.randint(len(teacher_states), (train.batch_size,), generator=g)
            terms["teacher_mse"] = nn.functional.mse_loss(controller(teacher_states[idx]), teacher_u[idx]) / \
                plant.u_scale**2
        if stability:
            states = closed.visited[torch.randint(len(closed.visited), (train.batch_size,), generator=g)]
            terms["relu_instability"] = relu_instability(controller.net, states, radius)
        if lipschitz_budget is not None:
            terms["lipschitz_excess"] = nn.functional.relu(
                differentiable_spectral_product(controller) / lipschitz_budget - 1)
        for k, v in terms.items():  # in this order: a sum's rounding depends on it
            if k in _TERMS:
                loss = loss + _TERMS[k](train, v)
        terms = {k: float(v.detach()) if isinstance(v, torch.Tensor) else v for k, v in terms.items()}
        if not _apply(loss, optim, scheduler, trainable, train.grad_clip):
            skipped += 1
            log.warning("%s: non-finite %s at iteration %d; step skipped", tag,
                        "gradient" if torch.isfinite(loss) else "loss", it)
        if it % 10 == 0:
            for k, v in {"loss": loss.item(), **terms}.items():
                loop.held.log_scalar(f"{tag}/{k}", v, step=it)

    seconds = loop.run(step, lambda at: loop.offer(f"iteration {at}", at, score(controller),
                                                   copy.deepcopy(controller.state_dict())))
    selected, best, best_state = loop.selection.chosen
    controller.load_state_dict(best_state)
    history = loop.history
    card = {"selected": selected, "best": best, "history": history, "skipped_steps": skipped,
            "wall_time_s": seconds, "seconds": loop.seconds, "iterations": int(train.iterations),
            "stopped_at": loop.stopped_at,
            **({"saveable_pool": len(pool), "saveable_pool_s": pool_s} if pool is not None else {})}
    return controller.eval(), card


def saved_by(plant: ControlSystem, *controllers: nn.Module) -> Callable[[torch.Tensor], torch.Tensor]:
    """``states -> [B]``: which of them one of ``controllers`` keeps in X without disturbance (a witness that they
    can be saved, for :func:`cocktail.verify.reach.proved_unsaveable`)."""
    def saved(states: torch.Tensor) -> torch.Tensor:
        loop, flags = ClosedLoop(plant, margin=0.0, sharpness=1.0), torch.zeros(len(states), dtype=torch.bool)
        for controller in controllers:
            with torch.no_grad():
                loop.rollout(controller, states, torch.zeros(plant.horizon, *states.shape))
            flags |= loop.safe
        return flags
    return saved


PROOF_KIND = "cocktail.unsaveable_proof"


def saveable_states(plant: ControlSystem, states: torch.Tensor, *witnesses: nn.Module,
                    cache: Path | None = None) -> torch.Tensor:
    """``states`` less those proved unsaveable (:func:`cocktail.verify.reach.proved_unsaveable`), the plant's own
    proof asked only of the states none of the ``witnesses`` (controllers) saves. With ``cache`` (a directory) the
    proof of the same states on the same plant is read back, not made again: ``direct`` and kappa*'s refinement draw
    the same pool (the same seed and size), and on threed its LPs take about 30 s."""
    path = None
    if cache is not None:
        key = hashlib.sha256(states.numpy().tobytes() + OmegaConf.to_yaml(plant.cfg).encode()).hexdigest()[:16]
        path = Path(cache) / f"{key}.pt"
        with contextlib.suppress(ArtefactError, KeyError):  # none yet, or a broken one: proved again, overwritten
            kept = load_torch(path, kind=PROOF_KIND)
            if torch.equal(kept["states"], states):
                log.info("saveable states: the proof of these %d states read from %s", len(states), path)
                return states[~kept["unsaveable"]]
    dead = proved_unsaveable(plant, states, saved_by(plant, *witnesses))
    if path is not None:
        save_torch({"kind": PROOF_KIND, "states": states, "unsaveable": dead}, path)
    return states[~dead]


def relu_instability(net: nn.Sequential, states: torch.Tensor, radius: torch.Tensor) -> torch.Tensor:
    """How far the ReLUs' hyperplanes cut the boxes ``states +- radius`` (interval bounds through ``net``): for each
    neuron ``min(u, -l)`` where it is unstable (``l < 0 < u``), over its half-range ``(u - l) / 2``, so in [0, 1];
    the mean over neurons and boxes. A ReLU stable over every box an attacked trajectory visits costs the
    verifier's enclosure no gap there (docs/verification.md)."""
    pre = []
    ibp(list(net), states - radius, states + radius, pre_activation=pre)
    shares = [nn.functional.relu(torch.minimum(hi, -lo)) / ((hi - lo) / 2).clamp_min(1e-12)
              for layer, lo, hi in pre if isinstance(layer, nn.ReLU)]
    return torch.cat(shares, -1).mean() if shares else torch.zeros(())


def closed_loop_fgsm(loop: ClosedLoop, controller: nn.Module, s0: torch.Tensor, noise: torch.Tensor,
                     box: torch.Tensor) -> torch.Tensor:
    """One sign-gradient step on every step's observation perturbation that increases the safety penalty of the
    whole closed-loop trajectory (through the plant): ``box * sign(d penalty / d delta)``, ``[T, B, n]``."""
    delta = torch.zeros((*noise.shape[:2], s0.shape[-1]), requires_grad=True)
    penalty, _, _ = loop.rollout(controller, s0, noise, delta)
    (grad,) = torch.autograd.grad(penalty.sum(), delta)
    return (box * grad.sign()).detach()
