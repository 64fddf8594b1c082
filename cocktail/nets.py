"""The feed-forward controller network shared by neural experts and distilled students."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch
from torch import nn

from cocktail.io import ArtefactError, load_torch, save_torch

ACTIVATIONS = {"relu": nn.ReLU, "tanh": nn.Tanh, "sigmoid": nn.Sigmoid}
# what a file holds (io.load_torch checks it): a controller checkpoint (distill/*.pt, experts, the zoo), and an
# exported controllers/<method>.pt (cocktail.export)
CHECKPOINT_KIND = "cocktail.controller"
EXPORT_KIND = "cocktail.exported_controller"
BOUNDABLE = (nn.Linear, nn.ReLU, nn.Tanh, nn.Sigmoid)  # the layers the verifiers (cocktail.verify.bounds) bound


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
        from torchrl.modules import MLP  # here: TorchRL's import is most of a verifier's start, and ONNX needs none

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

    def layers(self) -> list[nn.Module]:
        """The network as float64 ``[Linear, act, ..., Linear]`` (the tanh output and its scale as two more layers)."""
        layers = [double_layer(layer) for layer in self.net]
        if self.spec.output == "tanh":
            m = self.spec.out_features
            layers += [nn.Tanh(), linear_layer(torch.diag(self.out_scale.double()), torch.zeros(m))]
        return layers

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


def linear_layer(weight: torch.Tensor, bias: torch.Tensor) -> nn.Linear:
    """A float64 ``nn.Linear`` with the given weight ``[m, n]`` and bias ``[m]``."""
    lin = nn.Linear(weight.shape[1], weight.shape[0]).double()
    with torch.no_grad():
        lin.weight.copy_(torch.as_tensor(weight, dtype=torch.float64))
        lin.bias.copy_(torch.as_tensor(bias, dtype=torch.float64))
    return lin


def double_layer(layer: nn.Module) -> nn.Module:
    """A float64 copy of a Linear (with its effective weight, parametrisations included) or an activation."""
    if isinstance(layer, nn.Linear):
        return linear_layer(layer.weight.detach(), layer.bias.detach())
    if isinstance(layer, BOUNDABLE):
        return type(layer)()
    raise TypeError(f"cannot bound layer {layer!r}: only Linear, ReLU, Tanh and Sigmoid")


def as_layers(controller: nn.Module) -> list[nn.Module]:
    """A controller as the float64 layer list the verifiers bound: its own ``layers()`` (single networks and linear
    controllers have one), or an ``nn.Sequential`` of Linear / ReLU / Tanh / Sigmoid; raises for the others.

    Example:
        >>> net = MLPController(MLPSpec(2, 1, [4]))
        >>> [type(layer).__name__ for layer in as_layers(net)]
        ['Linear', 'ReLU', 'Linear']
    """
    if hasattr(controller, "layers"):
        return controller.layers()
    if isinstance(controller, nn.Sequential):
        return [double_layer(x) for x in controller]
    raise TypeError(
        f"{type(controller).__name__} is not a feed-forward network of Linear/ReLU/Tanh/Sigmoid layers; "
        "mixtures (A_W, A_S) and polynomials cannot be bounded by CROWN"
    )


def layers_record(layers: list[nn.Module]) -> list[dict]:
    """A layer list as plain data (for an exported ``.pt``): ``{"linear": weight, "bias": bias}`` or
    ``{"activation": "ReLU"}`` per layer; :func:`layers_from_record` rebuilds it."""
    return [{"linear": layer.weight.detach().double().clone(), "bias": layer.bias.detach().double().clone()}
            if isinstance(layer, nn.Linear) else {"activation": type(layer).__name__} for layer in layers]


def layers_from_record(record: list[dict]) -> list[nn.Module]:
    """The float64 layers of :func:`layers_record`."""
    by_name = {cls.__name__: cls for cls in BOUNDABLE}
    out = []
    for entry in record:
        if "linear" in entry:
            out.append(linear_layer(entry["linear"], entry["bias"]))
        elif entry.get("activation") in by_name:
            out.append(by_name[entry["activation"]]())
        else:
            raise ValueError(f"not a layer of a boundable network: {entry!r}")
    return out
