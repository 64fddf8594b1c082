"""CROWN, IBP, the Lipschitz bounds and the Bernstein approximation contain what sampling finds."""

import torch
from conftest import ACTS, random_net
from hypothesis import given, settings
from hypothesis import strategies as st

from cocktail.verify.bernstein import approximate, bernstein_eval
from cocktail.verify.bounds import crown, forward, ibp
from cocktail.verify.lipschitz import local_lipschitz, sampled_lower_bound, spectral_product


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 10_000), n_in=st.integers(1, 4), width=st.integers(1, 24), depth=st.integers(1, 3),
       act=st.sampled_from(sorted(ACTS)), scale=st.floats(0.01, 3.0), parallel=st.booleans())
def test_crown_and_ibp_contain_the_network(seed, n_in, width, depth, act, scale, parallel):
    layers = random_net(seed, n_in, width, depth, act, n_out=2)
    g = torch.Generator().manual_seed(seed)
    lo = torch.randn(8, n_in, generator=g, dtype=torch.float64) * 2
    hi = lo + scale * torch.rand(8, n_in, generator=g, dtype=torch.float64)
    x = lo.unsqueeze(1) + (hi - lo).unsqueeze(1) * torch.rand(8, 500, n_in, generator=g, dtype=torch.float64)
    y = forward(layers, x)
    b = crown(layers, lo, hi, parallel=parallel)  # CROWN's adaptive lower ReLU lines, or DeepZ's parallel ones
    lower = (b.A_l.unsqueeze(1) @ x.unsqueeze(-1)).squeeze(-1) + b.b_l.unsqueeze(1)
    upper = (b.A_u.unsqueeze(1) @ x.unsqueeze(-1)).squeeze(-1) + b.b_u.unsqueeze(1)
    assert (lower <= y + 1e-9).all() and (y <= upper + 1e-9).all()
    i_lo, i_hi = ibp(layers, lo, hi)
    assert (i_lo.unsqueeze(1) <= y + 1e-9).all() and (y <= i_hi.unsqueeze(1) + 1e-9).all()
    c_lo, c_hi = b.concretize(lo, hi)
    assert (c_lo.unsqueeze(1) <= y + 1e-9).all() and (y <= c_hi.unsqueeze(1) + 1e-9).all()


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), width=st.integers(2, 16), act=st.sampled_from(sorted(ACTS)))
def test_lipschitz_bounds_are_ordered(seed, width, act):
    layers = random_net(seed, 2, width, 2, act)
    lo, hi = torch.tensor([-1.0, -1.0], dtype=torch.float64), torch.tensor([1.0, 1.0], dtype=torch.float64)
    sampled = sampled_lower_bound(layers, lo, hi, samples=2000, seed=seed)
    local = local_lipschitz(layers, lo[None], hi[None]).item()
    assert sampled <= local * (1 + 1e-9) + 1e-12
    assert local <= spectral_product(layers) * (1 + 1e-9)


def test_bernstein_error_bound_holds():
    layers = random_net(1, 2, 12, 1, "tanh")
    lo, hi = torch.tensor([-1.0, -0.5], dtype=torch.float64), torch.tensor([1.0, 0.5], dtype=torch.float64)
    result = approximate(layers, lo, hi, degree=4, target=10.0)  # one box
    assert result.partitions == 1
    from cocktail.verify.bernstein import _grid as grid
    nodes = grid(lo[None], hi[None], 5)
    coeffs = forward(layers, nodes)[..., 0]
    x = lo + (hi - lo) * torch.rand(20_000, 2, dtype=torch.float64)
    err = (forward(layers, x)[:, 0] - bernstein_eval(coeffs, lo[None], hi[None], x[None], 4)[0]).abs().max().item()
    assert err <= result.epsilon
    finer = approximate(layers, lo, hi, degree=4, target=result.epsilon / 4)
    assert finer.partitions > 1 and finer.epsilon <= result.epsilon / 4


def test_bernstein_splits_stop_at_the_grid_point_budget():
    """Bisection makes 2^n children a box and a box's bound costs (2 degree + 1)^n evaluations: max_points caps the
    boxes where max_partitions would not (3-D, degree 1: 3^3 points a box)."""
    layers = random_net(2, 3, 16, 1, "tanh")
    lo, hi = -torch.ones(3, dtype=torch.float64), torch.ones(3, dtype=torch.float64)
    by_boxes = approximate(layers, lo, hi, degree=1, target=1e-12, max_partitions=512)
    by_points = approximate(layers, lo, hi, degree=1, target=1e-12, max_partitions=512, max_points=100 * 3**3)
    assert by_boxes.partitions == 512 and by_points.partitions == 64  # 1, 8, 64: 512 boxes' points pass the budget
    assert not by_points.reached_target and by_points.epsilon >= by_boxes.epsilon


def test_crown_through_a_weight_every_box_shares_equals_the_plain_product():
    """The hidden layer behind a shared weight is relaxed through the layer before it in one product per sign of
    the weight; that must be exactly the plain backward step, W x (each box's slopes) then the layer before."""
    from cocktail.verify.bounds import _backward, hidden_bounds, relaxation

    for act in sorted(ACTS):
        first, activation, second = random_net(3, 3, 32, 2, act)[:3]  # Linear(3, 32), act, Linear(32, 32)
        g = torch.Generator().manual_seed(1)
        lo = torch.randn(16, 3, generator=g, dtype=torch.float64)
        hi = lo + torch.rand(16, 3, generator=g, dtype=torch.float64)
        pre = hidden_bounds([first, activation], lo, hi)
        b = _backward([first, activation, second], pre, 32, 16, torch.float64)
        a_l, c_l, a_u, c_u = (x.unsqueeze(-2) for x in relaxation(activation, *pre[0]))
        W, up = second.weight.double(), second.weight >= 0
        for slope, offset, A, bias in ((torch.where(up, a_u, a_l), torch.where(up, c_u, c_l), b.A_u, b.b_u),
                                       (torch.where(up, a_l, a_u), torch.where(up, c_l, c_u), b.A_l, b.b_l)):
            torch.testing.assert_close(A, (W * slope) @ first.weight.double(), rtol=0, atol=1e-12)
            plain = second.bias.double() + (W * offset).sum(-1) + (W * slope) @ first.bias.double()
            torch.testing.assert_close(bias, plain, rtol=0, atol=1e-12)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 10_000), width=st.integers(2, 24), depth=st.integers(1, 3), scale=st.floats(0.01, 2.0),
       parallel=st.booleans())
def test_relu_bounds_over_a_zonotope_take_the_box_where_it_proves_a_neuron_stable(seed, width, depth, scale,
                                                                                 parallel):
    """A ReLU layer's pre-activation ranges over a zonotope are taken over its box for the neurons the box proves
    stable: the relaxed network (every A and b) is exactly the one with the zonotope's ranges everywhere."""
    from cocktail.affine import Affine
    from cocktail.verify.bounds import LinearBounds, _backward, hidden_bounds

    layers = random_net(seed, 3, width, depth, "relu", n_out=2)
    g = torch.Generator().manual_seed(seed)
    Z = Affine(torch.randn(6, 3, generator=g, dtype=torch.float64),
               scale * torch.randn(6, 3, 7, generator=g, dtype=torch.float64), torch.zeros(6, 3, dtype=torch.float64))
    lo, hi = Z.box()
    everywhere = []  # the reference: every neuron's range over the zonotope
    for i, layer in enumerate(layers):
        if isinstance(layer, torch.nn.ReLU):
            b = _backward(layers[:i], everywhere, layers[i - 1].out_features, 6, torch.float64)
            everywhere.append(LinearBounds.concretize(b, lo, hi, Z))
    assert len(hidden_bounds(layers, lo, hi, over=Z)) == len(everywhere)
    fast, slow = crown(layers, lo, hi, over=Z, parallel=parallel), _backward(layers, everywhere, 2, 6, torch.float64,
                                                                             parallel)
    for a, b in ((fast.A_l, slow.A_l), (fast.A_u, slow.A_u), (fast.b_l, slow.b_l), (fast.b_u, slow.b_u)):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)
