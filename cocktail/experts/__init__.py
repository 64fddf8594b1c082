"""Experts: modules mapping observations ``[B, k]`` (the state, unless a Gymnasium plant maps it) to controls
``[B, m]`` (physical units, before clipping).

Every expert is an ``nn.Module`` with a boolean ``differentiable`` attribute: attacks differentiate through the
ones that are (all but an ONNX graph that is not a feed-forward network, which runs in onnxruntime). Experts trained
elsewhere (ONNX, Stable-Baselines3, TorchRL) are read by :mod:`cocktail.experts.imported`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import scipy.linalg
import torch
from omegaconf import DictConfig
from torch import nn

from cocktail.config import ZOO, ConfigError, require
from cocktail.experts.imported import OnnxNetwork, OnnxRuntimeController, onnx_expert, sb3_expert, torchrl_expert
from cocktail.io import ArtefactError
from cocktail.layout import RunDir
from cocktail.nets import MLPController, linear_layer
from cocktail.registry import Registry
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
    """``u = trim - K (s - centre)``: ``centre`` is 0, or, where a Gymnasium plant observes ``h(s)``, ``h(0)``;
    ``trim`` is the control that holds the plant at the origin (0 where u = 0 does, as on every shipped plant but
    TORA, whose specification writes x4' = u - 10)."""

    differentiable = True

    def __init__(self, gain: torch.Tensor, centre: torch.Tensor | None = None, trim: torch.Tensor | None = None):
        super().__init__()
        self.register_buffer("gain", gain.to(torch.float32))
        self.register_buffer("centre", torch.zeros(gain.shape[1]) if centre is None else centre.to(torch.float32))
        self.register_buffer("trim", torch.zeros(gain.shape[0]) if trim is None else trim.to(torch.float32))
        # a constant of the export, not a MatMul in it
        self.register_buffer("offset", self.gain @ self.centre + self.trim)

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        return nn.functional.linear(state, -self.gain, self.offset)  # exports as one Gemm

    def layers(self) -> list[nn.Module]:
        """One float64 Linear layer, ``-K`` with bias ``K centre + trim``: the verifiers bound it like a network."""
        K = self.gain.double()
        return [linear_layer(-K, K @ self.centre.double() + self.trim.double())]


def lqr_gain(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Discrete-time LQR gain ``K = (R + B'PB)^-1 B'PA``, P from scipy's DARE solver."""
    P = scipy.linalg.solve_discrete_are(A, B, Q, R)
    return np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)


def trim_control(plant: ControlSystem) -> torch.Tensor:
    """The control that makes the origin a fixed point of the disturbance-free step: 0 where it already is, else a
    few Gauss-Newton steps from 0 (the first exact for a plant affine in u, up to float32)."""
    zero_s, u = torch.zeros(1, plant.state_dim), torch.zeros(plant.control_dim)
    for _ in range(3):
        drift = plant.next_state(zero_s, u[None])[0]
        if not bool(drift.abs().max() > 1e-6):
            break
        _, B = plant.linearize(u=u)
        u = u - (torch.linalg.pinv(B.double()) @ drift.double()).float()
    return u


def lqr_controller(plant: ControlSystem, q, r) -> LinearController:
    trim = trim_control(plant)
    A, B = plant.linearize(u=trim)
    for name, M in (("A", A), ("B", B)):
        bad = (~torch.isfinite(M)).nonzero().tolist()
        if bad:
            raise ArtefactError(f"expert lqr: the Jacobian {name} of {plant.cfg.name} linearised at the origin (state 0, "
                                f"u 0) has non-finite entries at {bad}: LQR needs a plant differentiable there")
    Q = np.diag(q) if len(q) else np.eye(plant.state_dim)
    R = np.diag(r) if len(r) else np.eye(plant.control_dim)
    K = torch.from_numpy(lqr_gain(A.double().numpy(), B.double().numpy(), Q, R))
    if not plant.maps_observation:
        return LinearController(K, trim=trim)
    # controllers read o = h(s): the state gain through the pseudo-inverse of h's Jacobian at the origin, about h(0)
    zero = torch.zeros(plant.state_dim, dtype=torch.float64)
    C = torch.autograd.functional.jacobian(lambda s: plant.observe(s[None])[0], zero)
    return LinearController(K @ torch.linalg.pinv(C), plant.observe(zero[None])[0], trim)


# kind -> builder(name, cfg, plant, run_dir) -> the expert module; extra["check"](cfg, key, system) refuses impossible
# settings of that kind, naming the key (called by cocktail.validate before any stage runs)
EXPERTS = Registry("expert kind")


def _checkpoint(name: str, cfg: DictConfig, plant: ControlSystem, run_dir: Path | None) -> Path:
    """The file of an mlp / onnx expert: a checkpoint retrained in ``run_dir/experts`` wins over ``cfg.path``."""
    path = Path(cfg.path)
    retrained = RunDir(run_dir).expert(name) if run_dir is not None else None
    if retrained is not None and retrained.is_file():
        return retrained
    if not path.is_file() and path.parent.parent == ZOO:  # a zoo expert this system does not ship
        shipped = sorted(p.stem for p in path.parent.glob("*") if p.suffix in (".pt", ".zip", ".onnx"))
        raise ArtefactError(f"system {plant.cfg.name} has no zoo expert {name!r} ({path}); its zoo holds "
                            f"{shipped}, and lqr works on every plant; or train it: stage=experts expert=[{name}]")
    return path


def _check_path(cfg: DictConfig, key: str, system) -> None:
    require(cfg.path is not None, f"{key}.path", f"a {cfg.kind} expert needs a checkpoint path")


def _check_polynomial(cfg: DictConfig, key: str, system) -> None:
    n, m = len(system.state_names), len(system.control.low)
    require(m == 1, key, f"a polynomial expert gives one control; {system.name} takes {m}")
    require(len(cfg.coefficients) > 0, f"{key}.coefficients", "needs at least one term")
    require(len(cfg.powers) == len(cfg.coefficients), f"{key}.powers", "needs one row per coefficient")
    for row in cfg.powers:
        require(len(row) == n, f"{key}.powers", f"each row needs {n} exponents (one per state)")
        require(all(p >= 0 for p in row), f"{key}.powers", "exponents must be >= 0")


def _check_lqr(cfg: DictConfig, key: str, system) -> None:
    n, m = len(system.state_names), len(system.control.low)
    require(len(cfg.q) in (0, n), f"{key}.q", f"expected {n} values (diagonal of Q) or [] for identity")
    require(all(v >= 0 for v in cfg.q), f"{key}.q", "must be >= 0")
    require(len(cfg.r) in (0, m), f"{key}.r", f"expected {m} values (diagonal of R) or [] for identity")
    require(all(v > 0 for v in cfg.r), f"{key}.r", "must be > 0")


EXPERTS.register("mlp", lambda name, cfg, plant, run_dir: MLPController.load(_checkpoint(name, cfg, plant, run_dir)),
                 doc="a feed-forward network checkpoint (the zoo's DDPG actors)", check=_check_path)
EXPERTS.register("onnx", lambda name, cfg, plant, run_dir: onnx_expert(_checkpoint(name, cfg, plant, run_dir)),
                 doc="an ONNX file: a torch module if feed-forward, else run in onnxruntime", check=_check_path)
EXPERTS.register("sb3", lambda name, cfg, plant, run_dir: sb3_expert(_checkpoint(name, cfg, plant, run_dir),
                                                                      plant.obs_dim, plant.control_dim, cfg.trusted),
                 doc="a Stable-Baselines3 .zip (any algorithm): its deterministic action", check=_check_path)
EXPERTS.register("torchrl", lambda name, cfg, plant, run_dir: torchrl_expert(_checkpoint(name, cfg, plant, run_dir),
                                                                              cfg.trusted),
                 doc="a TorchRL actor saved with torch.save(actor, path)", check=_check_path)
EXPERTS.register("polynomial", lambda name, cfg, plant, run_dir: PolynomialController(
    list(cfg.coefficients), [list(p) for p in cfg.powers], cfg.scale), doc="u = scale * sum_k c_k prod_j s_j^p_kj",
    check=_check_polynomial)
EXPERTS.register("lqr", lambda name, cfg, plant, run_dir: lqr_controller(plant, list(cfg.q), list(cfg.r)),
                 doc="the DARE gain of the plant linearised at the origin", check=_check_lqr)


def build_expert(name: str, cfg: DictConfig, plant: ControlSystem, run_dir: Path | None = None) -> nn.Module:
    """Build one expert from its config (``cfg.kind``, a kind of :data:`EXPERTS`), checked against the plant."""
    expert = EXPERTS[cfg.kind].entry(name, cfg, plant, run_dir)
    _check_shapes(name, expert, plant)
    return expert.eval()


def _check_shapes(name: str, expert: nn.Module, plant: ControlSystem) -> None:
    k = plant.obs_dim
    expects = expert.spec.in_features if isinstance(expert, MLPController) else None
    if isinstance(expert, OnnxRuntimeController):
        dims = expert.session.get_inputs()[0].shape
        expects = dims[-1] if isinstance(dims[-1], int) else None
    elif isinstance(expert, OnnxNetwork):
        expects = next(x for x in expert.layers() if isinstance(x, nn.Linear)).in_features
    seen = "observes" if k != plant.state_dim else "has"
    if expects is not None and expects != k:
        raise ArtefactError(f"expert {name!r} expects {expects} inputs, but plant {plant.cfg.name} {seen} {k} "
                            f"{'values' if k != plant.state_dim else 'states'}")
    probe = torch.zeros(2, k)
    with torch.no_grad():
        out = expert(probe)
    if out.shape != (2, plant.control_dim):
        raise ArtefactError(
            f"expert {name!r} maps inputs [B, {k}] to {tuple(out.shape[1:])}, "
            f"but {plant.cfg.name} needs controls [B, {plant.control_dim}]"
        )


def build_experts(experts: DictConfig, plant: ControlSystem, run_dir: Path | None = None) -> nn.ModuleDict:
    """All experts of ``cfg.expert``, in config order, for ``plant``."""
    if not experts:
        raise ConfigError("expert: no experts selected: choose some, e.g. expert=[ddpg_a,ddpg_b]")
    return nn.ModuleDict({name: build_expert(name, e, plant, run_dir) for name, e in experts.items()})
