"""Experts: modules mapping states ``[B, n]`` to controls ``[B, m]`` (physical units, before clipping).

Every expert is an ``nn.Module`` with a boolean ``differentiable`` attribute: attacks differentiate through the
ones that are (all but ONNX, which runs in onnxruntime).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import scipy.linalg
import torch
from omegaconf import DictConfig
from torch import nn

from cocktail.config import ZOO, ConfigError, ExpertKind
from cocktail.io import ArtefactError
from cocktail.nets import MLPController
from cocktail.systems import ControlSystem


class PolynomialController(nn.Module):
    """``u = scale * sum_k c_k prod_j s_j ** p_kj``."""

    differentiable = True

    def __init__(self, coefficients, powers, scale: float = 1.0):
        super().__init__()
        self.register_buffer("coefficients", torch.tensor(coefficients, dtype=torch.float32))
        self.register_buffer("powers", torch.tensor(powers, dtype=torch.float32))
        self.scale = float(scale)

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        monomials = (state.unsqueeze(-2) ** self.powers).prod(-1)  # [B, K]
        return self.scale * (monomials @ self.coefficients).unsqueeze(-1)


class LinearController(nn.Module):
    """``u = -K s``."""

    differentiable = True

    def __init__(self, gain: torch.Tensor):
        super().__init__()
        self.register_buffer("gain", gain.to(torch.float32))

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        return -state @ self.gain.T


def lqr_gain(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Discrete-time LQR gain ``K = (R + B'PB)^-1 B'PA``, P from scipy's DARE solver."""
    P = scipy.linalg.solve_discrete_are(A, B, Q, R)
    return np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)


def lqr_controller(plant: ControlSystem, q, r) -> LinearController:
    A, B = plant.linearize()
    for name, M in (("A", A), ("B", B)):
        bad = (~torch.isfinite(M)).nonzero().tolist()
        if bad:
            raise ArtefactError(f"expert lqr: the Jacobian {name} of {plant.cfg.name} linearised at the origin (state 0, "
                                f"u 0) has non-finite entries at {bad}: LQR needs a plant differentiable there")
    Q = np.diag(q) if len(q) else np.eye(plant.state_dim)
    R = np.diag(r) if len(r) else np.eye(plant.control_dim)
    K = lqr_gain(A.double().numpy(), B.double().numpy(), Q, R)
    return LinearController(torch.from_numpy(K))


class OnnxController(nn.Module):
    """Any ONNX file with input state ``[B, n]`` and output u ``[B, 1]``; runs in onnxruntime (no gradients)."""

    differentiable = False

    def __init__(self, path: str | Path):
        super().__init__()
        import onnxruntime

        path = Path(path)
        if not path.is_file():
            raise ArtefactError(f"ONNX file not found: {path}")
        try:
            self.session = onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])
        except Exception as e:
            raise ArtefactError(f"ONNX file {path} cannot be loaded: {e}") from e
        self.input_name = self.session.get_inputs()[0].name
        self.path = path

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        (out,) = self.session.run(None, {self.input_name: state.detach().cpu().numpy().astype(np.float32)})
        return torch.from_numpy(out).to(state.dtype).reshape(state.shape[0], -1)


def build_expert(name: str, cfg: DictConfig, plant: ControlSystem, run_dir: Path | None = None) -> nn.Module:
    """Build one expert from its config; a checkpoint retrained in ``run_dir/experts`` wins over the zoo."""
    kind = ExpertKind(cfg.kind)
    if kind is ExpertKind.polynomial:
        expert = PolynomialController(list(cfg.coefficients), [list(p) for p in cfg.powers], cfg.scale)
    elif kind is ExpertKind.lqr:
        expert = lqr_controller(plant, list(cfg.q), list(cfg.r))
    else:
        path = Path(cfg.path)
        retrained = run_dir / "experts" / f"{name}.pt" if run_dir is not None else None
        if retrained is not None and retrained.is_file():
            path = retrained
        elif not path.is_file() and path.parent.parent == ZOO:  # a zoo expert this system does not ship
            shipped = sorted(p.stem for p in path.parent.glob("*.pt"))
            raise ArtefactError(f"system {plant.cfg.name} has no zoo expert {name!r} ({path}); its zoo holds "
                                f"{shipped}, and lqr works on every plant; or train it: stage=experts expert=[{name}]")
        expert = MLPController.load(path) if kind is ExpertKind.mlp else OnnxController(path)
    _check_shapes(name, expert, plant)
    return expert.eval()


def _check_shapes(name: str, expert: nn.Module, plant: ControlSystem) -> None:
    expects = expert.spec.in_features if isinstance(expert, MLPController) else None
    if isinstance(expert, OnnxController):
        dims = expert.session.get_inputs()[0].shape
        expects = dims[-1] if isinstance(dims[-1], int) else None
    if expects is not None and expects != plant.state_dim:
        raise ArtefactError(f"expert {name!r} expects {expects} inputs, but plant {plant.cfg.name} has "
                            f"{plant.state_dim} states")
    probe = torch.zeros(2, plant.state_dim)
    with torch.no_grad():
        out = expert(probe)
    if out.shape != (2, plant.control_dim):
        raise ArtefactError(
            f"expert {name!r} maps states [B, {plant.state_dim}] to {tuple(out.shape[1:])}, "
            f"but {plant.cfg.name} needs controls [B, {plant.control_dim}]"
        )


def build_experts(experts: DictConfig, plant: ControlSystem, run_dir: Path | None = None) -> nn.ModuleDict:
    """All experts of ``cfg.expert``, in config order, for ``plant``."""
    if not experts:
        raise ConfigError("expert: no experts selected: choose some, e.g. expert=[ddpg_a,ddpg_b]")
    return nn.ModuleDict({name: build_expert(name, e, plant, run_dir) for name, e in experts.items()})
