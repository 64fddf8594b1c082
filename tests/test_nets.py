"""The networks' own tanh (``cocktail.nets.tanh``): the function and derivative of torch's, exported and bounded as
torch's."""

import numpy as np
import onnx
import onnxruntime as ort
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from torch import nn

from cocktail.export import export_onnx
from cocktail.nets import MLPController, MLPSpec, Tanh, as_layers, layers_from_record, layers_record, tanh
from cocktail.verify.lipschitz import spectral_product

floats = st.floats(-40, 40, allow_nan=False, width=32)
BATCH = 1024 * 64  # a training batch of a 64-unit layer: the fast path's size


@settings(max_examples=200, deadline=None)
@given(st.lists(floats, min_size=1, max_size=64))
def test_tanh_is_torchs_within_float32_rounding_and_so_is_its_gradient(values):
    x = torch.tensor(values).repeat(BATCH // len(values) + 1).requires_grad_(True)  # large enough for the fast path
    exact = torch.tanh(x.detach().double())
    y = tanh(x)
    assert type(y.grad_fn).__name__ == "_TanhBackward"
    assert (y.double() - exact).abs().max() <= 2.5e-7
    assert y.abs().max() <= 1  # never outside tanh's range, as a bound on the network would assume
    (grad,) = torch.autograd.grad(y.sum(), x)
    assert torch.allclose(grad.double(), 1 - exact**2, atol=5e-7)


def test_tanh_at_the_ends_and_on_nan():
    x = torch.tensor([0.0, float("inf"), -float("inf"), 1e30, -1e30, float("nan")]).repeat(BATCH // 6 + 1)
    y = tanh(x)[:6]
    assert y[:5].tolist() == [0.0, 1.0, -1.0, 1.0, -1.0] and y[5].isnan()


def test_small_tensors_and_torch_func_transforms_get_torchs_own_tanh():
    x = torch.randn(8, 3, requires_grad=True)
    assert torch.equal(tanh(x), torch.tanh(x)) and type(tanh(x).grad_fn).__name__ == "TanhBackward0"
    big = torch.randn(2, BATCH)  # each sample over the fast path's size, under vmap and grad
    assert torch.equal(torch.func.vmap(tanh)(big), torch.tanh(big))
    grad = torch.func.vmap(torch.func.grad(lambda v: tanh(2 * v).sum()))(big)
    assert torch.allclose(grad, 2 * (1 - torch.tanh(2 * big) ** 2), atol=1e-6)


def test_a_tanh_network_exports_as_tanh_and_is_bounded_as_torchs(tmp_path):
    torch.manual_seed(0)
    net = MLPController(MLPSpec(3, 2, [16, 16], "tanh", "tanh", [2.0, 0.5]))
    assert isinstance(net.net[1], Tanh)
    path = export_onnx(net, 3, tmp_path / "net.onnx")
    assert [n.op_type for n in onnx.load(path).graph.node].count("Tanh") == 3
    x = np.random.default_rng(0).normal(size=(64, 3)).astype(np.float32) * 3
    (u,) = ort.InferenceSession(str(path)).run(None, {"state": x})
    assert np.abs(u - net(torch.from_numpy(x)).detach().numpy()).max() < 1e-6
    layers = as_layers(net)  # the verifiers' float64 layers hold torch's own class, and round-trip by its name
    assert [type(m) for m in layers if not isinstance(m, nn.Linear)] == [nn.Tanh] * 3
    assert [type(m) for m in layers_from_record(layers_record(layers))] == [type(m) for m in layers]
    first, second = net.net[0], net.net[2]
    norms = [torch.linalg.matrix_norm(m.weight.detach(), ord=2).item() for m in (first, second)]
    assert spectral_product([first, net.net[1], second]) == norms[0] * norms[1]  # its Lipschitz constant is tanh's 1
