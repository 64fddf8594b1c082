"""Controller files as the layer lists the verifiers bound: ONNX, project checkpoints, exported controllers and the
POLAR / ReachNN text format."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch import nn

from cocktail.io import ArtefactError, load_torch
from cocktail.nets import (
    CHECKPOINT_KIND,
    EXPORT_KIND,
    MLPController,
    MLPSpec,
    as_layers,
    layers_from_record,
    linear_layer,
)
from cocktail.systems import ControlSystem
from cocktail.verify.polar import read_polar


def layers_from_onnx(path: Path) -> list[nn.Module]:
    """Read a feed-forward ONNX controller (Gemm / MatMul+Add, Relu, Tanh, Sigmoid, Mul by a constant), ignoring a
    final clip (Min/Max/Clip: the closed-loop verifiers clip to U themselves)."""
    import onnx
    from onnx import numpy_helper

    try:
        model = onnx.load(str(path))
    except Exception as e:
        raise ArtefactError(f"ONNX file {path} cannot be read: {e}") from e
    consts = {t.name: numpy_helper.to_array(t) for t in model.graph.initializer}
    for node in model.graph.node:
        if node.op_type == "Constant":
            consts[node.output[0]] = numpy_helper.to_array(node.attribute[0].t)
    layers: list[nn.Module] = []

    def linear(W: np.ndarray, b: np.ndarray) -> nn.Linear:
        return linear_layer(torch.from_numpy(np.array(W, dtype=np.float64)), torch.from_numpy(np.array(b, dtype=np.float64)))

    acts = {"Relu": nn.ReLU, "Tanh": nn.Tanh, "Sigmoid": nn.Sigmoid}
    dims = model.graph.input[0].type.tensor_type.shape.dim
    width = dims[-1].dim_value if dims else 0  # of the current values (an elementwise Neg needs it)
    pending = None  # the weight of a MatMul waiting for its Add

    def push(layer: nn.Module) -> None:
        nonlocal pending, width
        if pending is not None:  # a MatMul with no Add: a layer without bias
            W, pending = pending, None
            push(linear(W, np.zeros(W.shape[0])))
        layers.append(layer)
        width = layer.out_features if isinstance(layer, nn.Linear) else width

    for node in model.graph.node:
        op = node.op_type
        if op == "Constant":
            continue
        if op == "Gemm":
            attrs = {a.name: a for a in node.attribute}
            W = consts[node.input[1]]
            if not (attrs.get("transB") and attrs["transB"].i):
                W = W.T
            push(linear(W, consts[node.input[2]] if len(node.input) > 2 else np.zeros(W.shape[0])))
        elif op == "MatMul":
            W = consts[node.input[1]].T
            if pending is not None:
                push(linear(pending, np.zeros(pending.shape[0])))
            pending = W
        elif op == "Add" and pending is not None:
            W, pending = pending, None
            push(linear(W, consts[node.input[1]]))
        elif op in acts:
            push(acts[op]())
        elif op == "Mul" and any(i in consts for i in node.input):  # a constant scale
            scale = next(consts[i] for i in node.input if i in consts).reshape(-1)
            push(linear(np.diag(scale), np.zeros(len(scale))))
        elif op == "Neg":  # of a constant (folded), or of the values: the linear layer -I
            if node.input[0] in consts:
                consts[node.output[0]] = -consts[node.input[0]]
            else:
                n = pending.shape[0] if pending is not None else width
                push(linear(-np.eye(n), np.zeros(n)))
        elif op == "Identity":  # the exporter passes some constants (a buffer such as u_max) through Identity
            if node.input[0] in consts:
                consts[node.output[0]] = consts[node.input[0]]
        elif op in ("Min", "Max", "Clip"):  # the clip to U: the closed-loop verifiers clip themselves
            continue
        else:
            raise ArtefactError(f"{path}: ONNX operator {op} is not supported by the verifiers "
                                "(feed-forward Gemm/MatMul/Add/Neg/Relu/Tanh/Sigmoid/Mul networks only; an exported "
                                "A_W or A_S is a mixture of experts, not one network: verify kappa_star instead)")
    if pending is not None:
        layers.append(linear(pending, np.zeros(pending.shape[0])))
    return layers


def load_layers(path: Path) -> list[nn.Module]:
    """A controller file as layers: ONNX, a project checkpoint (distill/*.pt, experts, zoo) or an exported
    ``controllers/<method>.pt``. A mixture (A_W, A_S) is refused with the reason."""
    path = Path(path)
    if path.suffix == ".onnx":
        if not path.is_file():
            raise ArtefactError(f"ONNX file not found: {path}")
        return layers_from_onnx(path)
    if path.suffix != ".pt":  # the POLAR / ReachNN text format (controllers/<method>.polar, a ReachNN benchmark)
        return read_polar(path)
    ckpt = load_torch(path)
    if ckpt.get("kind") == CHECKPOINT_KIND:
        return as_layers(MLPController.load(path))
    if ckpt.get("kind") == EXPORT_KIND:
        if "layers" in ckpt:
            try:
                return layers_from_record(ckpt["layers"])
            except (ValueError, KeyError, TypeError, RuntimeError) as e:
                raise ArtefactError(f"{path}: its layers cannot be rebuilt: {e}") from e
        if "spec" not in ckpt:
            raise ArtefactError(f"{path} holds {ckpt['method']}, which is not one feed-forward network (a mixture of "
                                "experts such as A_W or A_S, or a polynomial): the verifiers need a single network or "
                                "a linear controller, such as controllers/kappa_star.pt or an exported lqr expert")
        model = MLPController(MLPSpec(**ckpt["spec"]))
        model.load_state_dict(ckpt["network_state_dict"])
        return as_layers(model)
    raise ArtefactError(f"{path} is not a controller file (kind {ckpt.get('kind')!r}; expected {CHECKPOINT_KIND!r} "
                        f"or {EXPORT_KIND!r})")


def check_input_size(layers: list[nn.Module], plant: ControlSystem, what: str) -> None:
    """A network whose input size is not what the plant's controllers read is refused with both numbers."""
    first = next(layer for layer in layers if isinstance(layer, nn.Linear))
    if first.in_features != plant.obs_dim:
        reads = f"observes {plant.obs_dim} values" if plant.maps_observation else f"has {plant.state_dim} states"
        raise ArtefactError(f"{what} expects {first.in_features} inputs, but plant {plant.cfg.name} {reads}")
