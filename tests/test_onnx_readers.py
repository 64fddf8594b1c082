"""Networks as the field ships them: ONNX files from MATLAB, Keras and PyTorch exporters read as layers that agree with
onnxruntime, and what cannot be read refused in one line naming the operator."""

import numpy as np
import onnx
import onnxruntime
import pytest
import torch
from onnx import TensorProto, helper, numpy_helper
from torch import nn

from cocktail.io import ArtefactError
from cocktail.verify.readers import layers_from_onnx

RNG = np.random.default_rng(0)


def weights(*shape):
    return RNG.uniform(-1, 1, shape).astype(np.float32)


def save(nodes, inits, inp, out, path, opset=13):
    graph = helper.make_graph(nodes, "net", [inp], [out], [numpy_helper.from_array(v, k) for k, v in inits.items()])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", opset)])
    onnx.checker.check_model(model)
    onnx.save(model, path)
    return path


def matlab_net(path):
    """MATLAB's export: a [1, 1, 1, n] image input, its mean subtracted, a kernel as wide as the input, 1x1 Convs,
    Flatten, and an output offset and scale as the benchmark's u = f(x) - 10 would be written into the graph."""
    inits = {"mean": weights(1, 1, 1, 4), "W1": weights(8, 1, 1, 4), "b1": weights(8), "W2": weights(3, 8, 1, 1),
             "b2": weights(3), "offset": np.array([-10.0], np.float32), "scale": np.array([2.0], np.float32)}
    nodes = [helper.make_node("Sub", ["x", "mean"], ["s"]),
             helper.make_node("Conv", ["s", "W1", "b1"], ["c1"], kernel_shape=[1, 4]),
             helper.make_node("Relu", ["c1"], ["r1"]),
             helper.make_node("Conv", ["r1", "W2", "b2"], ["c2"], kernel_shape=[1, 1]),
             helper.make_node("Tanh", ["c2"], ["t2"]),
             helper.make_node("Flatten", ["t2"], ["f"], axis=1),
             helper.make_node("Add", ["f", "offset"], ["o"]),
             helper.make_node("Mul", ["scale", "o"], ["u"])]
    return save(nodes, inits, helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 1, 1, 4]),
                helper.make_tensor_value_info("u", TensorProto.FLOAT, [1, 3]), path)


def keras_net(path):
    """tf2onnx's export of a Keras Sequential: MatMul + Add with a named batch dimension, an output divided by a
    constant and a constant subtracted from it."""
    inits = {"W1": weights(4, 6), "b1": weights(6), "W2": weights(6, 2), "b2": weights(2),
             "d": np.array([4.0, 0.5], np.float32), "c": np.array([1.0, -3.0], np.float32)}
    nodes = [helper.make_node("MatMul", ["x", "W1"], ["m1"]), helper.make_node("Add", ["m1", "b1"], ["a1"]),
             helper.make_node("Sigmoid", ["a1"], ["h"]), helper.make_node("MatMul", ["h", "W2"], ["m2"]),
             helper.make_node("Add", ["b2", "m2"], ["a2"]), helper.make_node("Div", ["a2", "d"], ["q"]),
             helper.make_node("Sub", ["c", "q"], ["u"]), helper.make_node("Identity", ["u"], ["y"])]
    return save(nodes, inits, helper.make_tensor_value_info("x", TensorProto.FLOAT, ["N", 4]),
                helper.make_tensor_value_info("y", TensorProto.FLOAT, ["N", 2]), path)


class Normalised(nn.Module):
    """A PyTorch controller that normalises its input and rescales its output inside the graph."""

    def __init__(self):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(3, 16), nn.ReLU(), nn.Linear(16, 16), nn.Tanh(), nn.Linear(16, 1))
        self.register_buffer("mean", torch.tensor([0.5, -1.0, 2.0]))
        self.register_buffer("std", torch.tensor([2.0, 0.5, 1.5]))

    def forward(self, x):
        return 3.0 * self.net((x - self.mean) / self.std) + 0.25


def pytorch_net(path):
    torch.manual_seed(0)
    torch.onnx.export(Normalised().eval(), (torch.zeros(2, 3),), str(path), input_names=["x"], output_names=["u"],
                      dynamic_axes={"x": {0: "b"}, "u": {0: "b"}}, dynamo=False)
    return path


@pytest.mark.parametrize("make", [matlab_net, keras_net, pytorch_net])
def test_an_exported_network_reads_and_agrees_with_onnxruntime(make, tmp_path):
    path = make(tmp_path / "net.onnx")
    layers = layers_from_onnx(path)
    assert all(isinstance(x, (nn.Linear, nn.ReLU, nn.Tanh, nn.Sigmoid)) for x in layers)
    session = onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    first = session.get_inputs()[0]
    n = layers[0].in_features
    x = RNG.uniform(-3, 3, (200, n))
    shape = [d if isinstance(d, int) else 1 for d in first.shape]
    ref = np.stack([session.run(None, {first.name: row.reshape(shape).astype(np.float32)})[0].reshape(-1) for row in x])
    ours = nn.Sequential(*layers)(torch.from_numpy(x.astype(np.float32).astype(np.float64))).detach().numpy()
    np.testing.assert_allclose(ours, ref, rtol=1e-6, atol=1e-6)


def test_an_operator_the_verifiers_cannot_read_is_named_in_one_line(tmp_path):
    inits = {"W": weights(4, 3)}
    nodes = [helper.make_node("MatMul", ["x", "W"], ["m"]), helper.make_node("Softmax", ["m"], ["u"])]
    path = save(nodes, inits, helper.make_tensor_value_info("x", TensorProto.FLOAT, ["N", 4]),
                helper.make_tensor_value_info("u", TensorProto.FLOAT, ["N", 3]), tmp_path / "softmax.onnx")
    with pytest.raises(ArtefactError, match="ONNX operator Softmax is not supported") as refused:
        layers_from_onnx(path)
    assert "mixture" not in str(refused.value) and "\n" not in str(refused.value)
    inits = {"W1": weights(4, 1), "W2": weights(4, 1)}  # two branches on the input: as a mixture's experts
    nodes = [helper.make_node("MatMul", ["x", "W1"], ["a"]), helper.make_node("MatMul", ["x", "W2"], ["b"]),
             helper.make_node("Add", ["a", "b"], ["u"])]
    path = save(nodes, inits, helper.make_tensor_value_info("x", TensorProto.FLOAT, ["N", 4]),
                helper.make_tensor_value_info("u", TensorProto.FLOAT, ["N", 1]), tmp_path / "branches.onnx")
    with pytest.raises(ArtefactError, match="MatMul of an earlier value.*mixture"):
        layers_from_onnx(path)
