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
from cocktail.systems import PlantModel
from cocktail.verify.polar import read_polar

AFFINE_OPS = ("Gemm", "MatMul", "Conv", "Add", "Sub", "Mul", "Div", "Neg")


def _affine_node(op, node, attrs, consts, computed, shape, n, refuse):
    """An affine ONNX node as ``(M, c, shape)``: its values are ``M x + c`` of the ``n`` values ``x`` before it, and
    ``shape`` what they are as an image afterwards (None once flat)."""
    if op == "Gemm":
        M = consts[node.input[1]]
        M = (M if attrs.get("transB") else M.T) * attrs.get("alpha", 1.0)
        c = consts[node.input[2]].reshape(-1) * attrs.get("beta", 1.0) if len(node.input) > 2 else 0.0
        return M, np.broadcast_to(c, M.shape[:1]), None
    if op == "MatMul":
        if node.input[1] not in consts:
            refuse("ONNX operator MatMul of a computed right-hand side")
        M = consts[node.input[1]].T
        return M, np.zeros(M.shape[0]), None
    if op == "Conv":
        K = consts[node.input[1]]  # [out, C, kh, kw]
        if shape is None or tuple(K.shape[1:]) != tuple(shape) or any(attrs.get("pads", [0])) or attrs.get("group", 1) != 1:
            refuse(f"ONNX operator Conv with kernel {list(K.shape)} on values {shape} (only a kernel as large as its "
                   "input, a dense layer, is)")
        return K.reshape(K.shape[0], -1), consts[node.input[2]] if len(node.input) > 2 else np.zeros(len(K)), (
            K.shape[0], 1, 1)
    if op == "Neg":
        return -np.eye(n), np.zeros(n), shape
    const = next(consts[i] for i in node.input if i in consts)  # Add, Sub, Mul, Div by a constant
    c = np.broadcast_to(const.reshape(-1), (n,)).astype(np.float64)
    first = node.input[0] == computed
    if op == "Add":
        return np.eye(n), c, shape
    if op == "Sub":
        return np.eye(n) * (1 if first else -1), -c if first else c, shape
    if op == "Mul":
        return np.diag(c), np.zeros(n), shape
    if not first:
        refuse("ONNX operator Div of a constant by a computed value")
    return np.diag(1 / c), np.zeros(n), shape


def layers_from_onnx(path: Path) -> list[nn.Module]:
    """Read a feed-forward ONNX controller as float64 layers, as MATLAB, Keras and PyTorch export them: Gemm,
    MatMul + Add, a 1x1 (or whole-input) Conv on a ``[1, C, H, W]`` input, Relu / Tanh / Sigmoid, an input mean
    subtracted or any constant added, multiplied or divided (folded into the neighbouring affine layer), and
    Flatten / Reshape / Squeeze / Unsqueeze / Identity, which do not reorder a flat vector. A final clip
    (Min / Max / Clip) is dropped: the closed-loop verifiers clip to U themselves. Anything else is refused in one
    line naming the operator."""
    import onnx
    from onnx import numpy_helper

    try:
        model = onnx.load(str(path))
    except Exception as e:
        raise ArtefactError(f"ONNX file {path} cannot be read: {e}") from e
    graph = model.graph
    consts = {t.name: numpy_helper.to_array(t).astype(np.float64) for t in graph.initializer}
    for node in graph.node:
        if node.op_type == "Constant":
            consts[node.output[0]] = numpy_helper.to_array(node.attribute[0].t).astype(np.float64)
    inputs = [i for i in graph.input if i.name not in consts]
    dims = [d.dim_value for d in inputs[0].type.tensor_type.shape.dim] if inputs else []
    # the values as (channels, height, width) while they are an image (a MATLAB export's [1, 1, 1, n] input), and
    # the affine map applied so far, W x + b, folded until an activation needs it as a layer
    shape = tuple(dims[1:]) if len(dims) == 4 else None
    width = int(np.prod(dims[1:])) if dims and all(dims[1:]) else (dims[-1] if dims else 0)
    layers: list[nn.Module] = []
    W, b = np.eye(width), np.zeros(width)
    current = inputs[0].name if inputs else None

    def affine(M: np.ndarray, c: np.ndarray) -> None:  # the values become M x + c
        nonlocal W, b
        W, b = M @ W, M @ b + c

    def refuse(what: str):
        branches = sum(i.name in n.input for i in inputs for n in graph.node)
        mixture = " (the graph reads its input in several branches, as an exported mixture of experts, A_W or " \
                  "A_S, does: verify one network, such as kappa_star)" if branches > 1 else ""
        raise ArtefactError(f"{path}: {what} is not supported by the verifiers{mixture}; a feed-forward network of "
                            "Gemm / MatMul / Conv (1x1) / Add / Sub / Mul / Div by constants and Relu / Tanh / "
                            "Sigmoid reads")

    for node in graph.node:
        op, attrs = node.op_type, {a.name: onnx.helper.get_attribute_value(a) for a in node.attribute}
        if op == "Constant":
            continue
        if all(i in consts for i in node.input if i):  # a computation on constants only (Identity, Neg, ...)
            if op in ("Identity", "Neg") and node.input[0] in consts:
                consts[node.output[0]] = consts[node.input[0]] * (-1 if op == "Neg" else 1)
                continue
            refuse(f"ONNX operator {op} on constants")
        computed = [i for i in node.input if i and i not in consts]
        if computed != [current]:  # a chain: every node reads the one value the node before it made
            refuse(f"ONNX operator {op} of {'two computed values' if len(computed) > 1 else 'an earlier value'}")
        current = node.output[0]
        if op in AFFINE_OPS:
            M, c, shape = _affine_node(op, node, attrs, consts, computed[0], shape, len(b), refuse)
            affine(M, c)
        elif op in ("Relu", "Tanh", "Sigmoid"):
            layers += [linear_layer(torch.from_numpy(W), torch.from_numpy(b)), {"Relu": nn.ReLU, "Tanh": nn.Tanh,
                                                                                 "Sigmoid": nn.Sigmoid}[op]()]
            W, b = np.eye(len(b)), np.zeros(len(b))
        elif op in ("Flatten", "Reshape", "Squeeze", "Unsqueeze", "Identity"):
            if shape is not None and op != "Identity" and shape[1:] != (1, 1) and shape[0] != 1:
                refuse(f"ONNX operator {op} of values shaped {shape}")
            shape = None if op != "Identity" else shape
        elif op in ("Min", "Max", "Clip"):  # the clip to U: the closed-loop verifiers clip themselves
            continue
        else:
            refuse(f"ONNX operator {op}")
    if not np.array_equal(W, np.eye(len(b))) or b.any() or not layers:  # the affine map after the last activation
        layers.append(linear_layer(torch.from_numpy(W), torch.from_numpy(b)))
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


def check_input_size(layers: list[nn.Module], plant: PlantModel, what: str) -> None:
    """A network whose input size is not what the plant's controllers read is refused with both numbers."""
    first = next(layer for layer in layers if isinstance(layer, nn.Linear))
    if first.in_features != plant.obs_dim:
        reads = f"observes {plant.obs_dim} values" if plant.maps_observation else f"has {plant.state_dim} states"
        raise ArtefactError(f"{what} expects {first.in_features} inputs, but plant {plant.cfg.name} {reads}")
