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


def linear_settings(refine: DictConfig) -> DictConfig:
    """The linear candidate's training settings: ``refine``'s, but those ``refine.linear`` sets itself."""
    own = {k: v for k, v in refine.linear.items() if k != "enabled"}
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
