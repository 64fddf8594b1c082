"""The feed-forward controller network shared by neural experts and distilled students."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch
from torch import nn
from torchrl.modules import MLP

from cocktail.io import ArtefactError, load_torch, save_torch

ACTIVATIONS = {"relu": nn.ReLU, "tanh": nn.Tanh, "sigmoid": nn.Sigmoid}
CHECKPOINT_KIND = "cocktail.controller"


@dataclass
class MLPSpec:
    """Architecture of an :class:`MLPController`; stored in every checkpoint to rebuild it."""

    in_features: int
    out_features: int
    hidden: list[int] = field(default_factory=lambda: [64, 64])
    activation: str = "relu"
    # "tanh": u = out_scale * tanh(net(s)), bounded like a DDPG actor; "linear": u = net(s).
    output: str = "linear"
    out_scale: list[float] | None = None
    # Spectrally normalised Linear layers (torch's spectral_norm parametrisation): each layer's spectral norm
    # is held at about 1, which bounds the product of spectral norms by construction.
    spectral_norm: bool = False

    def __post_init__(self):
        if self.activation not in ACTIVATIONS:
            raise ValueError(f"activation must be one of {sorted(ACTIVATIONS)}, got {self.activation!r}")
        if self.output not in ("tanh", "linear"):
            raise ValueError(f"output must be 'tanh' or 'linear', got {self.output!r}")
        if self.output == "tanh" and self.out_scale is None:
            raise ValueError("output='tanh' needs out_scale")


class MLPController(nn.Module):
    """``u = net(s)`` (or ``out_scale * tanh(net(s))``): states ``[B, n]`` to controls ``[B, m]``."""

    differentiable = True

    def __init__(self, spec: MLPSpec):
        super().__init__()
        self.spec = spec
        self.net = MLP(
            in_features=spec.in_features,
            out_features=spec.out_features,
            num_cells=list(spec.hidden),
            activation_class=ACTIVATIONS[spec.activation],
        )
        if spec.spectral_norm:
            for layer in self.net:
                if isinstance(layer, nn.Linear):
                    nn.utils.parametrizations.spectral_norm(layer)
        scale = spec.out_scale if spec.out_scale is not None else [1.0] * spec.out_features
        self.register_buffer("out_scale", torch.tensor(scale, dtype=torch.float32))

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        out = self.net(state)
        return self.out_scale * torch.tanh(out) if self.spec.output == "tanh" else out

    def save(self, path: str | Path, **extra) -> Path:
        return save_torch(
            {"kind": CHECKPOINT_KIND, "spec": asdict(self.spec), "state_dict": self.state_dict(), **extra}, path
        )

    @classmethod
    def load(cls, path: str | Path) -> "MLPController":
        ckpt = load_torch(path, kind=CHECKPOINT_KIND)
        try:
            model = cls(MLPSpec(**ckpt["spec"]))
            model.load_state_dict(ckpt["state_dict"])
        except (KeyError, TypeError, ValueError, RuntimeError) as e:
            raise ArtefactError(f"checkpoint {path}: cannot rebuild the controller: {e}") from e
        return model
