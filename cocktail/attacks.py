"""Perturbations of the *observed* state: random noise and optimised attacks.

An attack maps (controller, true states) to a perturbation ``delta`` inside the box ``|delta_j| <= eps * scale_j``.
:class:`AttackedController` composes it with a controller, ``u = controller(s + delta)``, so the evaluator runs every
method, every attack and every budget through the same closed-loop rollout, and the plant always evolves from
the true state.

Gradients come from autograd where the controller is differentiable and from central finite differences
otherwise (an ONNX expert), so every attack works on every controller kind, mixtures included.
"""

from __future__ import annotations

from typing import Callable

import torch
from omegaconf import OmegaConf
from torch import nn

from cocktail.config import require
from cocktail.registry import Registry

# kind -> factory(box, plant, seed, cfg) for ``conf/attack/<name>.yaml``'s ``kind``
ATTACKS = Registry("attack kind")


def input_gradient(fn: Callable[..., torch.Tensor], x: torch.Tensor, context: tuple[torch.Tensor, ...],
                   differentiable: bool, h: float = 1e-3) -> torch.Tensor:
    """Per-row gradient of ``fn(x, *context)`` (one objective per row) with respect to ``x``.

    ``context`` holds per-row tensors the objective needs besides ``x`` (the clean output, the true state).
    """
    if differentiable:
        x = x.detach().requires_grad_(True)
        with torch.enable_grad():
            (grad,) = torch.autograd.grad(fn(x, *context).sum(), x)
        return grad
    # central differences: all 2n probes of all rows in one batched call
    n = x.shape[-1]
    steps = torch.eye(n, dtype=x.dtype) * h  # [n, n]
    probes = torch.cat([x.unsqueeze(1) + steps, x.unsqueeze(1) - steps], dim=1).reshape(-1, n)
    repeated = tuple(c.repeat_interleave(2 * n, dim=0) for c in context)
    with torch.no_grad():
        values = fn(probes, *repeated).reshape(x.shape[0], 2, n)
    return (values[:, 0] - values[:, 1]) / (2 * h)


class Attack(nn.Module):
    """Base: the perturbation box and seeded generators; subclasses implement :meth:`perturb`.

    ``box`` is ``[n]``, or ``[k, n]`` for k budgets at once: the batch is then k equal blocks of rows, block j
    perturbed within ``box[j]`` with its own generator (seeded alike), so one call gives exactly what k separate
    attacks would (the evaluator runs every budget of an attack in one batch this way).
    """

    def __init__(self, box: torch.Tensor, seed: int = 0):
        super().__init__()
        box = box.to(torch.float32)
        self.register_buffer("box", box if box.dim() == 2 else box.unsqueeze(0))
        self.generators = [torch.Generator().manual_seed(seed) for _ in range(len(self.box))]

    def row_box(self, state: torch.Tensor) -> torch.Tensor:
        """The box of every row of ``state``: ``[B, n]``."""
        k = len(self.box)
        if state.shape[0] % k:
            raise ValueError(f"a batch of {state.shape[0]} rows cannot be cut into {k} blocks, one per budget")
        return self.box.repeat_interleave(state.shape[0] // k, dim=0)

    def uniform(self, shape, radius: torch.Tensor) -> torch.Tensor:
        """Uniform in ``[-radius, radius]`` (per row), each block drawn from its own generator."""
        rows = shape[0] // len(self.generators)
        draws = [torch.rand((rows, *shape[1:]), generator=g) for g in self.generators]
        return (torch.cat(draws) * 2 - 1) * radius

    @staticmethod
    def project(delta: torch.Tensor, box: torch.Tensor) -> torch.Tensor:
        return torch.maximum(torch.minimum(delta, box), -box)

    def perturb(self, controller: nn.Module, state: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError


class NoAttack(Attack):
    def perturb(self, controller, state):
        return torch.zeros_like(state)


class UniformNoise(Attack):
    """Measurement noise, uniform in the box and fresh at every step (the paper's)."""

    def perturb(self, controller, state):
        return self.uniform(state.shape, self.row_box(state))


class OutputDeviation(Attack):
    """FGSM (``steps=1``, from a small random start) or PGD (``steps=k``, random start in the box) on the
    controller's own output deviation ``|kappa(s + delta) - kappa(s)|^2`` (the paper's FGSM attack), before the clip
    to U for every controller (a mixture's ``unclipped``): a clip inside a controller would zero its gradient where
    it saturates and so shield it from the attack that the others, clipped by the plant, take."""

    def __init__(self, box, seed=0, steps: int = 1, start: float = 0.1):
        super().__init__(box, seed)
        self.steps, self.start = int(steps), float(start)

    def perturb(self, controller, state):
        differentiable = getattr(controller, "differentiable", True)
        output = getattr(controller, "unclipped", controller)
        with torch.no_grad():
            clean = output(state)
        objective = lambda x, reference: (output(x) - reference).square().sum(-1)  # noqa: E731
        fgsm, box = self.steps == 1, self.row_box(state)
        delta = self.uniform(state.shape, box * (self.start if fgsm else 1.0))
        alpha = box if fgsm else 2.5 * box / self.steps
        for _ in range(self.steps):
            grad = input_gradient(objective, state + delta, (clean,), differentiable)
            delta = self.project(delta + alpha * grad.sign(), box)
        return delta.detach()


class SafetyAttack(Attack):
    """Closed-loop attack: projected sign-gradient ascent, through the differentiable plant, on how far the next
    ``horizon`` states go toward or past the boundary of X.

    The perturbed observation sets this step's control; the following ``horizon - 1`` steps are the controller
    acting on true states (disturbance-free). The objective is the largest normalised distance to X's centre,
    ``max_t max_j |s_j(t) - c_j| / halfwidth_j`` over X's bounded dimensions (> 1 means unsafe).
    """

    def __init__(self, box, plant, seed=0, steps: int = 5, horizon: int = 5, start: float = 0.5):
        super().__init__(box, seed)
        self.plant, self.steps, self.horizon, self.start = plant, int(steps), int(horizon), float(start)
        X = plant.safe
        self.register_buffer("bounded", X.bounded)
        self.register_buffer("halfwidth", X.scale)
        self.register_buffer("centre", X.centre)

    def boundary_distance(self, state: torch.Tensor) -> torch.Tensor:
        return (((state - self.centre).abs() / self.halfwidth) * self.bounded).amax(-1)

    def perturb(self, controller, state):
        differentiable = getattr(controller, "differentiable", True)
        plant = self.plant

        def objective(observed: torch.Tensor, true_state: torch.Tensor) -> torch.Tensor:
            s = plant.next_state(true_state, plant.clip_control(controller(observed)))
            worst = self.boundary_distance(s)
            for _ in range(self.horizon - 1):
                s = plant.next_state(s, plant.clip_control(controller(s)))
                worst = torch.maximum(worst, self.boundary_distance(s))
            return worst

        box = self.row_box(state)
        delta = self.uniform(state.shape, box * self.start)
        alpha = 2.5 * box / self.steps
        for _ in range(self.steps):
            grad = input_gradient(objective, state + delta, (state,), differentiable)
            delta = self.project(delta + alpha * grad.sign(), box)
        return delta.detach()


class AttackedController(nn.Module):
    """``u = controller(s + attack(s))``: what a controller does when its observation is perturbed."""

    def __init__(self, controller: nn.Module, attack: Attack):
        super().__init__()
        self.controller, self.attack = controller, attack

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        delta = self.attack.perturb(self.controller, state)
        with torch.no_grad():
            return self.controller(state + delta)


ATTACKS.register("none", lambda box, plant, seed, cfg: NoAttack(box, seed), label="clean", doc="no perturbation")
ATTACKS.register("noise", lambda box, plant, seed, cfg: UniformNoise(box, seed), label="noise",
                 doc=UniformNoise.__doc__.split("\n")[0])
ATTACKS.register("fgsm", lambda box, plant, seed, cfg: OutputDeviation(box, seed, steps=1, start=cfg.start),
                 label="FGSM", doc="one sign-gradient step on the output deviation (the paper's)")
ATTACKS.register("pgd", lambda box, plant, seed, cfg: OutputDeviation(box, seed, steps=cfg.steps, start=1.0),
                 label="PGD", doc="k projected sign-gradient steps on the output deviation")
ATTACKS.register("safety", lambda box, plant, seed, cfg: SafetyAttack(
    box, plant, seed, steps=cfg.steps, horizon=cfg.horizon, start=cfg.start), label="closed-loop safety",
    doc="sign-gradient ascent through the plant on the distance to X's boundary", needs_plant_gradient=True)


def runnable(attacks, plant) -> tuple[dict, dict[str, str]]:
    """The attacks of ``cfg.attack`` this plant can run, and, for the others, why not (a closed-loop attack needs
    gradients through the plant, which a black box such as a Gymnasium env has not)."""
    blocked = {name: f"{ATTACKS[a.kind].label} needs gradients through the plant; {plant.black_box}"
               for name, a in attacks.items()
               if ATTACKS[a.kind].extra.get("needs_plant_gradient") and plant.black_box is not None}
    return {name: a for name, a in attacks.items() if name not in blocked}, blocked


def capped(attacks, max_steps: int | None) -> dict:
    """``attacks`` (``cfg.attack``) with at most ``max_steps`` gradient steps each (``eval.max_attack_steps``)."""
    if max_steps is None:
        return dict(attacks)
    return {name: OmegaConf.merge(a, {"steps": min(int(a.steps), int(max_steps))}) for name, a in attacks.items()}


def configured(cfg) -> dict:
    """The run's attacks as every stage runs them: ``cfg.attack``, capped at ``cfg.eval.max_attack_steps``."""
    return capped(cfg.attack, cfg.eval.max_attack_steps)


def attack_without_plant_gradient(cfg, name: str | None, key: str):
    """The run's attack ``name`` (``cfg.attack``, capped as :func:`configured` caps it) for a use that has no
    gradient through the plant, None for None; a :class:`ConfigError` naming ``key`` if the run has no such attack or
    it needs that gradient."""
    if name is None:
        return None
    require(name in cfg.attack, key, f"{name} is not an attack of this run ({', '.join(cfg.attack) or 'none'}); "
            "name one of them, or null for none")
    require(not ATTACKS[cfg.attack[name].kind].extra.get("needs_plant_gradient"), key,
            f"{name} needs gradients through the plant, which this use has not")
    return configured(cfg)[name]


def make_attack(cfg, eps: float | list[float], plant, seed: int = 0) -> Attack:
    """An attack from its config (``conf/attack/*.yaml``) at budget ``eps`` (a fraction of the attack scale), or at
    several budgets at once, one per block of the batch (see :class:`Attack`)."""
    box = plant.attack_box(list(eps) if isinstance(eps, (list, tuple)) else float(eps))
    return ATTACKS[cfg.kind].entry(box, plant, seed, cfg)
