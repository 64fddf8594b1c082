"""The POLAR / ReachNN text network format, read and written, so controllers move between Cocktail and POLAR.

One value per line: the number of inputs, of outputs and of hidden layers; each hidden layer's width; one
activation per layer (``ReLU``, ``tanh``, ``sigmoid`` or ``Affine``, hidden layers then the output layer); then,
layer by layer and neuron by neuron, the neuron's incoming weights followed by its bias (the Sherlock order); and
last an output offset and scale, ``u = (y - offset) * scale``.

Example:
    >>> import torch, tempfile, pathlib
    >>> from torch import nn
    >>> layers = [nn.Linear(2, 3).double(), nn.ReLU(), nn.Linear(3, 1).double()]
    >>> path = write_polar(layers, pathlib.Path(tempfile.mkdtemp()) / "net.polar")
    >>> again = read_polar(path)
    >>> x = torch.rand(5, 2, dtype=torch.float64)
    >>> bool(torch.allclose(nn.Sequential(*layers)(x), nn.Sequential(*again)(x)))
    True
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import nn

from cocktail.io import ArtefactError, save_bytes

NAMES = {nn.ReLU: "ReLU", nn.Tanh: "tanh", nn.Sigmoid: "sigmoid"}
ACTIVATIONS = {"ReLU": nn.ReLU, "relu": nn.ReLU, "tanh": nn.Tanh, "sigmoid": nn.Sigmoid}


def write_polar(layers: list[nn.Module], path: Path, offset: float = 0.0, scale: float = 1.0) -> Path:
    """Write ``[Linear, act?, Linear, act?, ...]`` (a Linear not followed by an activation is ``Affine``)."""
    linears, acts = [], []
    for i, layer in enumerate(layers):
        if isinstance(layer, nn.Linear):
            nxt = layers[i + 1] if i + 1 < len(layers) else None
            linears.append(layer)
            acts.append(NAMES.get(type(nxt), "Affine") if nxt is not None else "Affine")
        elif type(layer) not in NAMES:
            raise ArtefactError(f"POLAR export: layer {layer!r} is not Linear, ReLU, Tanh or Sigmoid")
    lines = [linears[0].in_features, linears[-1].out_features, len(linears) - 1,
             *[lin.out_features for lin in linears[:-1]], *acts]
    for lin in linears:
        W, b = lin.weight.detach().double(), lin.bias.detach().double()
        for j in range(W.shape[0]):
            lines += [repr(v) for v in W[j].tolist()] + [repr(b[j].item())]
    lines += [repr(float(offset)), repr(float(scale))]
    return save_bytes(("\n".join(str(v) for v in lines) + "\n").encode(), path)


def read_polar(path: Path) -> list[nn.Module]:
    """The network of a POLAR file as float64 layers (the offset and scale become a final affine layer)."""
    path = Path(path)
    if not path.is_file():
        raise ArtefactError(f"POLAR network file not found: {path}")
    tokens = path.read_text().split()
    pos = 0

    def take(kind=float):
        nonlocal pos
        if pos >= len(tokens):
            raise ArtefactError(f"{path}: truncated POLAR network (ended after {pos} values)")
        pos += 1
        try:
            return kind(tokens[pos - 1])
        except ValueError as e:
            raise ArtefactError(f"{path}: value {pos} is {tokens[pos - 1]!r}, expected a {kind.__name__}") from e

    n_in, n_out, n_hidden = take(int), take(int), take(int)
    widths = [n_in] + [take(int) for _ in range(n_hidden)] + [n_out]
    acts = [take(str) for _ in range(n_hidden + 1)]
    layers: list[nn.Module] = []
    for k, act in enumerate(acts):
        lin = nn.Linear(widths[k], widths[k + 1]).double()
        W = torch.empty(widths[k + 1], widths[k], dtype=torch.float64)
        b = torch.empty(widths[k + 1], dtype=torch.float64)
        for j in range(widths[k + 1]):
            W[j] = torch.tensor([take() for _ in range(widths[k])], dtype=torch.float64)
            b[j] = take()
        with torch.no_grad():
            lin.weight.copy_(W)
            lin.bias.copy_(b)
        layers.append(lin)
        if act != "Affine":
            if act not in ACTIVATIONS:
                raise ArtefactError(f"{path}: activation {act!r} is not one of {sorted(set(ACTIVATIONS))} or Affine")
            layers.append(ACTIVATIONS[act]())
    offset, scale = take(), take()
    if offset != 0.0 or scale != 1.0:
        out = nn.Linear(n_out, n_out).double()
        with torch.no_grad():
            out.weight.copy_(torch.eye(n_out, dtype=torch.float64) * scale)
            out.bias.fill_(-offset * scale)
        layers.append(out)
    return layers
