"""Choosing kappa* with its proof in view: the certified share of the validation states among the selection's criteria.

A ReLU student distilled from a high-gain teacher can be as safe as its teacher and still unprovable: a few unstable
neurons near where the trajectories gather widen every reachable set by a gap proportional to its width, and a
slowly contracting mode never wins that width back (docs/verification.md, "Cartpole: a linear kappa* beside the network one"). A linear student has
no unstable neuron, so its sets contract with the closed loop, provided the loop is asymptotically stable. The refine
stage therefore refines a linear kappa* (started at the plant's LQR, :func:`linear_start`) beside the distilled
network, and :func:`most_provable` chooses between them on the validation states: among
the candidates the one selection rule counts as equally safe, the one certified from more validation states (by more
than ``tolerance``), else the one with less energy.
"""

from __future__ import annotations

import torch
from omegaconf import DictConfig, OmegaConf
from torch import nn

from cocktail.experts import lqr_controller
from cocktail.metrics import choose, equally_safe
from cocktail.nets import MLPController, MLPSpec, as_layers
from cocktail.systems import ControlSystem
from cocktail.verify.certify import certified_safe_rate


def linear_start(plant: ControlSystem) -> MLPController:
    """The linear candidate's start: the plant's LQR (Q = I, R = I, linearised at the origin) as a network with no
    hidden layer, ``u = W s + b`` with ``W = -K`` and ``b`` its offset (0 but where u = 0 does not hold the origin). A linear start must stabilise the loop: A_W's own
    linearisation need not (cartpole's has an eigenvalue of 1.0036, a cart that drifts, and no return box)."""
    lqr = lqr_controller(plant, [], [])
    net = MLPController(MLPSpec(plant.obs_dim, plant.control_dim, []))
    with torch.no_grad():
        net.net[0].weight.copy_(-lqr.gain)
        net.net[0].bias.copy_(lqr.offset)
    return net


def lqr_network(plant: ControlSystem, hidden: list[int], seed: int, samples: int = 1024,
                margin: float = 1.5) -> MLPController:
    """The plant's LQR (:func:`linear_start`) as a ReLU network of widths ``hidden``, every neuron active on a box
    ``margin`` x as wide as the observations the LQR's trajectories from X0 visit (seeded samples, until they leave
    X): on that box the network *is* the LQR, so it starts as safe and as provable as the linear candidate, and its
    refinement bends it only where that pays. A network distilled from a high-gain teacher starts with unstable
    neurons wherever the trajectories go, each a relaxation gap at every step of a proof; these start with none.

    The first layer has random directions scaled so that ``|W1 (o - centre)| <= 1`` on the box, with bias 1.05 (so
    every pre-activation is >= 0.05 there); later layers are nonnegative maps of nonnegative inputs plus 0.05; the
    output layer inverts the composition (its pseudo-inverse, exact as every width is at least the input's)."""
    if min(hidden, default=0) < plant.obs_dim:
        raise ValueError(f"lqr_network: every hidden width must be >= the observation's {plant.obs_dim}, got {hidden}")
    lqr = linear_start(plant)
    g = torch.Generator().manual_seed(seed)
    observe = plant.observe if plant.maps_observation else (lambda s: s)
    with torch.no_grad():
        s = plant.init.sample(samples, g)
        seen, alive = [observe(s)], torch.ones(samples, dtype=torch.bool)
        for t in range(plant.horizon):
            s = plant.next_state(s, plant.clip_control(lqr(observe(s))), step=t)
            alive &= plant.in_safe_set(s)[:, 0] & torch.isfinite(s).all(-1)
            seen.append(observe(s)[alive])
        seen = torch.cat(seen)
    lo, hi = plant.observation_box()
    centre = (lo + hi) / 2
    reach = margin * (seen - centre).abs().amax(0).clamp_min(1e-6)
    net = MLPController(MLPSpec(plant.obs_dim, plant.control_dim, list(hidden)))
    layers = [m for m in net.net if isinstance(m, nn.Linear)]
    with torch.no_grad():
        W = torch.randn(hidden[0], plant.obs_dim, generator=g)
        W = W / (W.abs() @ reach).unsqueeze(-1)
        M, m = W, 1.05 - W @ centre  # the hidden layer's pre-activation is M o + m (>= 0.05 on the box)
        layers[0].weight.copy_(W), layers[0].bias.copy_(m)
        for layer, width in zip(layers[1:-1], hidden[1:]):
            P = torch.rand(width, M.shape[0], generator=g) / M.shape[0]
            M, m = P @ M, P @ m + 0.05
            layer.weight.copy_(P), layer.bias.copy_(torch.full((width,), 0.05))
        K, b = lqr.net[0].weight, lqr.net[0].bias
        out = K @ torch.linalg.pinv(M)
        layers[-1].weight.copy_(out), layers[-1].bias.copy_(b - out @ m)
    return net


def lqr_network_widths(cfg: DictConfig) -> list[int]:
    """The LQR-started candidate's hidden widths: ``refine.lqr_network.hidden``, or kappa*'s (``distill.hidden``)."""
    hidden = cfg.refine.lqr_network.hidden
    return list(cfg.distill.hidden if hidden is None else hidden)


def lqr_network_start(cfg: DictConfig, plant: ControlSystem) -> MLPController:
    """The LQR-started candidate as ``cfg`` (the root config) sets it up: :func:`lqr_network` with its widths, the
    run's seed and ``refine.lqr_network.margin``."""
    return lqr_network(plant, lqr_network_widths(cfg), int(cfg.seed), margin=cfg.refine.lqr_network.margin)


def candidate_settings(refine: DictConfig, key: str) -> DictConfig:
    """A refine candidate's training settings: ``refine``'s, but those ``refine.<key>`` sets itself."""
    own = {k: v for k, v in refine[key].items() if k not in ("enabled", "hidden", "margin")}  # the start's
    return OmegaConf.merge(OmegaConf.to_container(refine, resolve=True), own)


def certified_share(controller: nn.Module, plant: ControlSystem, v, states: torch.Tensor, seed: int) -> float:
    """The share of ``states`` inside cells of X0 the certified verifier (``v`` is ``cfg.verifier``) proves safe for
    the whole horizon, absorbed by the grid invariant set (bounded X) or a return box as in the verify stage."""
    return certified_safe_rate(as_layers(controller), plant, v, seed).contains(states).double().mean().item()


def most_provable(candidates: dict[str, dict], tolerance: float) -> str:
    """Among the candidates :func:`~cocktail.metrics.equally_safe` with the safest (metrics with ``certified``, the
    certified share), those certified from within ``tolerance`` of the most certified one; among them, the one
    selection rule (:func:`cocktail.metrics.choose`: as safe, then the least energy)."""
    names = equally_safe(candidates)
    top = max(candidates[n].get("certified", 0.0) for n in names)
    return choose({n: candidates[n] for n in names if candidates[n].get("certified", 0.0) >= top - tolerance})
