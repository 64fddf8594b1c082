"""benchmarks/threed_frontier.py: its proofs of unsaveability never contradict a safe sequence, and the sequences its
inner LP finds are safe on the plant."""

import importlib.util
from pathlib import Path

import numpy as np
import pytest
import torch

spec = importlib.util.spec_from_file_location(
    "threed_frontier", Path(__file__).parents[1] / "benchmarks" / "threed_frontier.py")
frontier = importlib.util.module_from_spec(spec)
spec.loader.exec_module(frontier)

HORIZON = 30  # short, so that each LP takes milliseconds


def test_the_chain_reproduces_the_plant_without_its_square():
    """x_k, y_k, z_k of the affine maps plus x's z^2 terms are the plant's own states."""
    chain = frontier.Frontier(HORIZON)
    g = torch.Generator().manual_seed(0)
    s0 = frontier.initial_states(4, 1).double()
    u = 20 * torch.rand((4, HORIZON), generator=g, dtype=torch.float64) - 10
    states = frontier.rollout(s0, u).numpy()
    for i in range(4):
        xc, yc, zc = chain.constants(s0[i].numpy())
        z = zc + chain.z @ u[i].numpy()
        x = xc + chain.x @ u[i].numpy() + 0.5 * frontier.TAU * np.concatenate([[0], np.cumsum(z[:-1] ** 2)])
        np.testing.assert_allclose(z[1:], states[i, :, 2], atol=1e-9)
        np.testing.assert_allclose(yc[1:] + (chain.y @ u[i].numpy())[1:], states[i, :, 1], atol=1e-9)
        np.testing.assert_allclose(x[1:], states[i, :, 0], atol=1e-9)


def test_a_proof_of_unsaveability_never_meets_a_safe_sequence_and_the_inner_lp_finds_safe_ones():
    s0 = frontier.initial_states(150, 3).double()
    u, ok = frontier.shoot(s0, torch.zeros(len(s0), HORIZON, dtype=s0.dtype), iterations=300)
    chain = frontier.Frontier(HORIZON)
    proved = np.array([chain.unsaveable(s.numpy()) for s in s0])
    assert proved.any() and ok.any()  # neither check is empty
    assert not (proved & ok.numpy()).any()  # a proof never contradicts a witness
    # the inner LP, started from sequences that are not safe, returns only sequences safe on the plant itself
    found = 0
    for i in np.nonzero(~proved & ~ok.numpy())[0][:10].tolist() + np.nonzero(ok.numpy())[0][:5].tolist():
        seq = chain.inner_lp(s0[i].numpy(), np.zeros(HORIZON))
        if seq is not None:
            found += 1
            assert frontier.safe(s0[i:i + 1], torch.from_numpy(seq)[None]).item()
    assert found > 0


@pytest.mark.parametrize("state, unsaveable", [((0.0, 0.0, 0.0), False), ((0.5, 0.5, 0.5), True),
                                               ((0.45, 0.5, 0.3), True), ((-0.5, -0.5, -0.5), True)])
def test_known_states(state, unsaveable):
    """The origin rests under zero control; from x = 0.5 moving outwards, x leaves X at the first step whatever u."""
    assert frontier.Frontier(HORIZON).unsaveable(np.array(state)) is unsaveable
