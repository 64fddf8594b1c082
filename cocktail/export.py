"""Export of controllers: ``controllers/<method>.onnx`` and ``controllers/<method>.pt`` in the run dir.

The ONNX graph has input ``state`` float32 [B, n] (the raw physical state) and output ``u`` float32 [B, m], the
physical control already clipped to U, so that external verifiers (alpha-beta-CROWN, NNV, POLAR) read exactly the
controller the plant sees. The ``.pt`` holds the state dict and the config that rebuilds it.
"""

from __future__ import annotations

import copy
import io
import logging
from dataclasses import asdict
from pathlib import Path

import torch
from omegaconf import DictConfig, OmegaConf
from torch import nn
from torch.nn.utils import parametrize

from cocktail.config import to_container
from cocktail.io import load_torch, save_bytes, save_torch
from cocktail.layout import RunDir
from cocktail.nets import EXPORT_KIND, MLPController, as_layers, layers_record
from cocktail.systems import clip_box
from cocktail.verify.polar import write_polar

log = logging.getLogger(__name__)


class Clipped(nn.Module):
    """``clip(controller(s), U)``: the control the plant actually applies."""

    def __init__(self, controller: nn.Module, u_low, u_high):
        super().__init__()
        self.controller = controller
        self.register_buffer("u_low", torch.as_tensor(u_low, dtype=torch.float32).clone())
        self.register_buffer("u_high", torch.as_tensor(u_high, dtype=torch.float32).clone())

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        return clip_box(self.controller(state), self.u_low, self.u_high)


def frozen(controller: nn.Module) -> nn.Module:
    """A copy whose parametrised Linear layers (spectral_norm) are plain Linears with the effective weights.

    (``remove_parametrizations`` would edit the parametrised class, which a deep copy shares with the original.)
    """
    controller = copy.deepcopy(controller).eval()
    for parent in list(controller.modules()):
        for name, child in list(parent.named_children()):
            if isinstance(child, nn.Linear) and parametrize.is_parametrized(child):
                plain = nn.Linear(child.in_features, child.out_features, bias=child.bias is not None)
                with torch.no_grad():
                    plain.weight.copy_(child.weight)
                    if child.bias is not None:
                        plain.bias.copy_(child.bias)
                setattr(parent, name, plain)
    return controller


def export_onnx(controller: nn.Module, state_dim: int, path: str | Path) -> Path:
    """Write ``controller`` as ONNX with a dynamic batch dimension (atomically)."""
    buffer = io.BytesIO()
    torch.onnx.export(
        frozen(controller),
        (torch.zeros(2, state_dim),),
        buffer,
        input_names=["state"],
        output_names=["u"],
        dynamic_axes={"state": {0: "batch"}, "u": {0: "batch"}},
        dynamo=False,  # the TorchScript exporter handles these small feed-forward graphs without extra tooling
    )
    return save_bytes(buffer.getvalue(), path)


def is_exportable(controller: nn.Module) -> bool:
    """Only controllers built from torch modules (not an onnxruntime expert) can be exported."""
    return all(getattr(m, "differentiable", True) for m in controller.modules())


def export_controller(method: str, controller: nn.Module, cfg: DictConfig, plant, run_dir: Path) -> Path | None:
    """Write ``controllers/<method>.onnx`` and ``.pt`` (state dict, the plant's config and the seed); skip
    non-torch controllers."""
    if not is_exportable(controller):
        log.info("%s contains a non-torch expert; not exported", method)
        return None
    clipped = Clipped(controller, plant.u_low, plant.u_high).eval()
    out = RunDir(run_dir).controllers
    export_onnx(clipped, plant.obs_dim, out / f"{method}.onnx")
    # a single network (a student, a neural or linear expert) also carries its layers, so that it can be verified from
    # this file, and goes to POLAR / ReachNN's format (the clip to U is the verifier's, as in POLAR); a mixture has none
    network = {}
    if is_network(controller):
        layers = as_layers(frozen(controller))
        write_polar(layers, out / f"{method}.polar")
        network["layers"] = layers_record(layers)
        if isinstance(controller, MLPController):
            network.update(spec=asdict(controller.spec), network_state_dict=frozen(controller).state_dict())
    return save_torch(
        # the plant it controls (the training settings are in the cards; the verifier's are not the controller's)
        {"kind": EXPORT_KIND, "method": method, "config": {"system": to_container(cfg.system), "seed": cfg.seed},
         "state_dict": clipped.state_dict(),
         **network},
        out / f"{method}.pt",
    )


def is_network(controller: nn.Module) -> bool:
    """Whether ``controller`` is one feed-forward network the verifiers can bound (not a mixture, not a polynomial)."""
    try:
        as_layers(controller)
    except TypeError:
        return False
    return True


def load_exported_state(path: Path) -> tuple[str, DictConfig, dict]:
    """The method name, config (``system`` and ``seed``) and state dict of an exported ``.pt``."""
    ckpt = load_torch(path, kind=EXPORT_KIND)
    return ckpt["method"], OmegaConf.create(ckpt["config"]), ckpt["state_dict"]
