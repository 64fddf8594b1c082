"""Robust distillation of the mixed controller A_W into one small student MLP (kappa_D and kappa*).

A separate trainer, not part of the PPO loop: it reads a TorchRL replay buffer of (state, teacher control) pairs
collected from closed-loop rollouts of A_W, and fits a student with one of these losses (``distill.robust``):

* ``direct``: MSE to the teacher (kappa_D);
* ``fgsm_prob`` (the paper's, kappa*): with probability p a minibatch is replaced by its FGSM perturbation
  ``s + Delta * sign(grad_s MSE(student(s), u))`` (an ascent step on the loss), plus ``lambda * ||q||^2``;
* ``pgd``: k steps of projected sign-gradient ascent from a random start in the Delta-box, plus the L2 term.

``distill.spectral_norm`` builds the student from spectrally normalised layers (each Linear has spectral norm
at most 1, so the product of spectral norms is bounded by construction) as an option beyond the paper.
"""

from __future__ import annotations

import json
import logging
import shutil
import time
from pathlib import Path

import torch
from omegaconf import DictConfig
from tensordict import TensorDict
from torch import nn
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.record.loggers import Logger
from tqdm import tqdm

from cocktail.evaluation import as_policy
from cocktail.io import ArtefactError
from cocktail.nets import MLPController, MLPSpec
from cocktail.rollout import alive_mask, simulate
from cocktail.systems import ControlSystem, sample_box

log = logging.getLogger(__name__)
LOSSES = ("direct", "fgsm_prob", "pgd")


class ObservationNoise(nn.Module):
    """``controller(s + delta)``, delta uniform in ``[-scale, scale]`` and fresh at every call."""

    def __init__(self, controller: nn.Module, scale: torch.Tensor, generator: torch.Generator):
        super().__init__()
        self.controller, self.scale, self.generator = controller, scale, generator

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        noise = torch.rand(state.shape, generator=self.generator) * 2 - 1
        return self.controller(state + noise * self.scale)


def perturbation_box(cfg: DictConfig, plant: ControlSystem) -> torch.Tensor:
    """Delta: ``distill.delta`` if given, else ``distill.delta_frac`` times the attack scale, per dimension."""
    if cfg.distill.delta is not None:
        return torch.tensor(list(cfg.distill.delta), dtype=torch.float32)
    return cfg.distill.delta_frac * plant.attack_scale


def collect_teacher_data(teacher: nn.Module, cfg: DictConfig) -> ReplayBuffer:
    """(state, teacher control) pairs along A_W's closed-loop trajectories from sampled initial states.

    With ``distill.noisy_rollouts`` as many rollouts again run with uniform observation noise in the Delta-box,
    so the data also covers the neighbourhood of the nominal trajectories. The label is always the teacher's
    control at the *true* visited state. Only states before a trajectory leaves X are kept.
    """
    d = cfg.distill
    plant = ControlSystem(cfg.system, batch_size=d.num_rollouts, reward=cfg.reward, seed=d.seed)
    g = torch.Generator().manual_seed(d.seed)
    behaviours = [teacher]
    if d.noisy_rollouts:
        behaviours.append(ObservationNoise(teacher, perturbation_box(cfg, plant), g))
    states = []
    for behaviour in behaviours:
        traj = simulate(plant, as_policy(behaviour), sample_box(plant.init_low, plant.init_high, d.num_rollouts, g))
        states.append(traj["state"][alive_mask(traj)])
    states = torch.cat(states)
    with torch.no_grad():
        data = TensorDict({"state": states, "u": teacher(states)}, batch_size=[len(states)])
    buffer = ReplayBuffer(storage=LazyTensorStorage(len(data)), batch_size=d.batch_size)
    buffer.extend(data)
    return buffer


def save_buffer(buffer: ReplayBuffer, path: Path) -> None:
    """Write the buffer's storage atomically: dump into a temp dir, then rename it into place."""
    tmp = path.with_name(f".{path.name}.tmp")
    path.parent.mkdir(parents=True, exist_ok=True)
    shutil.rmtree(tmp, ignore_errors=True)
    buffer.dumps(tmp)
    if path.exists():
        shutil.rmtree(path)
    tmp.rename(path)


def load_buffer(path: Path, batch_size: int) -> ReplayBuffer:
    if not (path / "buffer_metadata.json").is_file():
        raise ArtefactError(f"distillation buffer not found or incomplete: {path}")
    try:
        size = json.loads((path / "storage" / "storage_metadata.json").read_text())["len"]
        buffer = ReplayBuffer(storage=LazyTensorStorage(size), batch_size=batch_size)
        buffer.loads(path)
    except Exception as e:
        raise ArtefactError(f"distillation buffer {path} is corrupt: {e}") from e
    return buffer


def make_student(cfg: DictConfig, plant: ControlSystem) -> nn.Module:
    d = cfg.distill
    spec = MLPSpec(plant.state_dim, plant.control_dim, list(d.hidden), d.activation, spectral_norm=d.spectral_norm)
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


def l2_penalty(student: nn.Module) -> torch.Tensor:
    return sum(p.square().sum() for p in student.parameters())


def train_student(buffer: ReplayBuffer, cfg: DictConfig, robust: str, tag: str, logger: Logger | None = None,
                  progress: bool = True) -> tuple[nn.Module, dict]:
    """Fit a student to the buffer's teacher labels with loss ``robust`` (``direct``, ``fgsm_prob``, ``pgd``)."""
    if robust not in LOSSES:
        raise ValueError(f"unknown distillation loss {robust!r}: expected one of {LOSSES}")
    d = cfg.distill
    torch.manual_seed(d.seed)
    plant = ControlSystem(cfg.system, batch_size=1, reward=cfg.reward)
    student = make_student(cfg, plant)
    delta = perturbation_box(cfg, plant)
    optim = torch.optim.Adam(student.parameters(), lr=d.lr)
    scheduler = torch.optim.lr_scheduler.CosineAnnealingLR(optim, T_max=d.steps, eta_min=0.05 * d.lr)
    g = torch.Generator().manual_seed(d.seed)
    lam = 0.0 if robust == "direct" else d.l2
    start = time.perf_counter()
    for step in tqdm(range(d.steps), desc=f"distill {tag}", disable=not progress, leave=False):
        batch = buffer.sample()
        s, u = batch["state"], batch["u"]
        if robust == "fgsm_prob" and torch.rand((), generator=g) < d.p:
            s = fgsm_step(student, s, u, delta)
        elif robust == "pgd":
            s = pgd_step(student, s, u, delta, d.pgd_steps, g)
        fit = nn.functional.mse_loss(student(s), u)
        loss = fit + lam * l2_penalty(student) if lam else fit
        optim.zero_grad()
        loss.backward()
        optim.step()
        scheduler.step()
        if logger is not None and step % 200 == 0:
            logger.log_scalar(f"distill/{tag}/mse", fit.item(), step=step)
    with torch.no_grad():
        data = buffer[:]
        mse = nn.functional.mse_loss(student(data["state"]), data["u"]).item()
    return student.eval(), {"wall_time_s": time.perf_counter() - start, "train_mse": mse, "loss": robust,
                            "pairs": len(buffer)}
