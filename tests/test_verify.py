"""Soundness of the verifiers: every bound must contain what sampling finds."""

import pytest
import torch
from conftest import make_cfg
from hypothesis import given, settings
from hypothesis import strategies as st
from torch import nn

from cocktail.export import export_controller
from cocktail.io import ArtefactError
from cocktail.lipschitz import local_lipschitz, sampled_lower_bound, spectral_product
from cocktail.nets import MLPController, MLPSpec
from cocktail.systems import ControlSystem
from cocktail.verify.affine import Affine
from cocktail.verify.bernstein import approximate, bernstein_eval
from cocktail.verify.bounds import as_layers, crown, forward, ibp
from cocktail.verify.reach import invariant_set, reach
from cocktail.verify.run import load_layers, verify_controllers

ACTS = {"relu": nn.ReLU, "tanh": nn.Tanh, "sigmoid": nn.Sigmoid}


def random_net(seed, n_in, width, depth, act, n_out=1):
    torch.manual_seed(seed)
    layers, d = [], n_in
    for _ in range(depth):
        layers += [nn.Linear(d, width), ACTS[act]()]
        d = width
    layers.append(nn.Linear(d, n_out))
    return as_layers(nn.Sequential(*layers))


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


@pytest.mark.parametrize("system", ["oscillator", "threed", "cartpole"])
def test_affine_dynamics_contain_sampled_successors(system):
    cfg = make_cfg(f"system={system}")
    plant = ControlSystem(cfg.system, batch_size=1)
    g = torch.Generator().manual_seed(0)
    n, K = plant.state_dim, 16
    lo = plant.init_low.double() + (plant.init_high - plant.init_low).double() * torch.rand(K, n, generator=g) * 0.8
    hi = lo + 0.1 * (plant.init_high - plant.init_low).double()
    Z = Affine.from_box(lo, hi)
    u = Affine(torch.full((K, 1), 3.0, dtype=torch.float64), torch.zeros(K, 1, n, dtype=torch.float64),
               torch.ones(K, 1, dtype=torch.float64))
    b_lo, b_hi = plant.dynamics(Z, u, plant.tau, **plant.params).box()
    x = lo.unsqueeze(1) + (hi - lo).unsqueeze(1) * torch.rand(K, 4000, n, generator=g, dtype=torch.float64)
    us = 2.0 + 2.0 * torch.rand(K, 4000, 1, generator=g, dtype=torch.float64)
    y = plant.dynamics(x, us, plant.tau, **plant.params)
    assert (y >= b_lo.unsqueeze(1) - 1e-12).all() and (y <= b_hi.unsqueeze(1) + 1e-12).all()


@pytest.mark.parametrize("system", ["oscillator", "threed"])
def test_simulated_trajectories_stay_inside_the_reachable_sets(system):
    cfg = make_cfg(f"system={system}")
    plant = ControlSystem(cfg.system, batch_size=1)
    layers = random_net(3, plant.state_dim, 16, 1, "relu")
    lo = (plant.init_low * 0.1).double()
    hi = lo + 0.05 * (plant.init_high - plant.init_low).double()
    result = reach(layers, plant, lo, hi, steps=10, max_splits=0, samples=5000)
    sims = result.simulated  # disturbance sampled
    for t in range(11):
        h_lo, h_hi = result.hull(t)
        assert (sims[:, t] >= h_lo - 1e-9).all() and (sims[:, t] <= h_hi + 1e-9).all(), t
    assert min(result.tightness) >= 1 - 1e-9


def test_invariant_cells_really_map_into_the_set():
    cfg = make_cfg("system=oscillator")
    plant = ControlSystem(cfg.system, batch_size=1)
    # an LQR-like stabilising feedback gives a non-empty invariant set
    lin = nn.Linear(2, 1).double()
    with torch.no_grad():
        lin.weight.copy_(torch.tensor([[-4.0, -6.0]]))
        lin.bias.zero_()
    result = invariant_set([lin], plant, cells_per_dim=32)
    assert 0.2 < result.area_fraction <= 1.0
    cells = result.cells
    idx = cells.nonzero().double()
    g = torch.Generator().manual_seed(0)
    s = result.grid_lo + (idx.repeat_interleave(50, 0) + torch.rand(len(idx) * 50, 2, generator=g, dtype=torch.float64)) * result.cell_size
    w = (torch.rand(s.shape, generator=g, dtype=s.dtype) * 2 - 1) * plant.disturbance.double()
    nxt = plant.dynamics(s, plant.clip_control(forward([lin], s)), plant.tau) + w
    j = torch.floor((nxt - result.grid_lo) / result.cell_size).long()
    assert ((j >= 0) & (j < 32)).all()
    assert cells[j[:, 0], j[:, 1]].all()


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


def test_verify_an_onnx_file_end_to_end(tmp_path):
    cfg = make_cfg("system=threed", "verifier=all", f"verifier.path={tmp_path / 'controllers' / 'k.onnx'}",
                   "verifier.bernstein.max_partitions=64")
    plant = ControlSystem(cfg.system, batch_size=1)
    torch.manual_seed(0)
    net = MLPController(MLPSpec(3, 1, [10]))
    with torch.no_grad():
        net.net[-1].weight.mul_(0.1)
    export_controller("k", net, cfg, plant, tmp_path)
    onnx_layers = load_layers(tmp_path / "controllers" / "k.onnx")
    x = torch.rand(50, 3, dtype=torch.float64) - 0.5
    torch.testing.assert_close(forward(onnx_layers, x), forward(as_layers(net), x), atol=1e-6, rtol=0)
    out = verify_controllers(cfg, tmp_path)
    r = out["controllers"]["k"]
    assert set(r) == {"lipschitz", "bernstein", "reach", "invariant"}
    assert r["reach"]["verdict"] in ("Safe", "Unsafe", "Unknown")
    assert (tmp_path / "verification.json").is_file() and (tmp_path / "figures" / "reach_k.png").is_file()


def test_verify_command_line_on_an_onnx_file(tmp_path):
    import subprocess
    import sys

    from conftest import ROOT

    cfg = make_cfg("system=oscillator")
    plant = ControlSystem(cfg.system, batch_size=1)
    torch.manual_seed(0)
    export_controller("student", MLPController(MLPSpec(2, 1, [8])), cfg, plant, tmp_path)
    proc = subprocess.run(
        [sys.executable, "-m", "cocktail.verify", "system=oscillator", "verifier=reach",
         f"verifier.path={tmp_path / 'controllers' / 'student.onnx'}", "verifier.reach.steps=5",
         "verifier.reach.init={low: [0.1, 0.1], high: [0.12, 0.12]}", f"hydra.run.dir={tmp_path / 'run'}"],
        cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    out = (tmp_path / "run" / "verification.json").read_text()
    assert '"verdict"' in out and '"steps": 5' in out
    assert "  reach: verdict " in proc.stdout and f"written: {tmp_path / 'run' / 'verification.json'}" in proc.stdout


def test_an_op_the_verifier_cannot_enclose_is_reported_not_raised(tmp_path):
    from cocktail.verify.run import verify_layers

    cfg = make_cfg("system=oscillator", "system.dynamics=conftest.log1p_oscillator", "verifier=all",
                   "verifier.invariant.cells=8", "verifier.reach.samples=100", "verifier.bernstein.max_partitions=4")
    plant = ControlSystem(cfg.system, batch_size=1)
    torch.manual_seed(0)
    layers = as_layers(MLPController(MLPSpec(2, 1, [8])))
    out = verify_layers("k", layers, cfg, plant, tmp_path)
    assert "log1p is not supported on affine forms" in out["reach"]["not_verifiable"]
    assert "log1p" in out["invariant"]["not_verifiable"]
    assert out["lipschitz"]["spectral_product"] > 0  # the verifiers that need no plant still run


def test_certified_boxes_are_safe_on_every_simulated_trajectory():
    """Every verdict re-checked: 10,000+ trajectories from the certified boxes never leave X."""
    from cocktail.experts import LinearController
    from cocktail.verify.reach import (
        certify,
        exact_bounds,
        invariant_set,
        sample_trajectories,
    )

    cfg = make_cfg("system=oscillator")
    plant = ControlSystem(cfg.system, batch_size=1)
    layers = as_layers(LinearController(torch.tensor([[2.0, 3.0]], dtype=torch.float64)))
    inv = invariant_set(layers, plant, 32)
    r = certify(layers, plant, 8, plant.horizon, max_splits=3, absorbers=(inv,), counterexamples=8)
    assert 0.5 < r.certified_fraction <= 1.0 and r.certified_fraction + r.falsified_fraction <= 1.0 + 1e-12
    lo, hi = r.boxes_lo[r.certified], r.boxes_hi[r.certified]
    per_box = max(1, 10_000 // len(lo))
    for i in torch.randperm(len(lo), generator=torch.Generator().manual_seed(0))[:200]:
        sims = sample_trajectories(layers, plant, lo[i], hi[i], plant.horizon, per_box, seed=int(i))
        assert ((sims >= plant.safe_low.double()) & (sims <= plant.safe_high.double())).all()
    # every falsified box comes with a counterexample that replays exactly: it starts in the box, follows the
    # closed loop with a disturbance inside the plant's bound, and leaves X
    assert r.falsified_fraction > 0  # about 1.25% of X0 leaves X in one step whatever u is
    paths, w = r.counterexample_paths, r.counterexample_disturbances
    lo, hi = r.boxes_lo[r.falsified], r.boxes_hi[r.falsified]
    assert len(paths) == len(lo) and ((paths[:, 0] >= lo) & (paths[:, 0] <= hi)).all()
    assert (w.abs() <= plant.disturbance.double()).all()
    s = paths[:, 0]
    for t in range(plant.horizon):
        s = plant.dynamics(s, plant.clip_control(forward(layers, s)), plant.tau, **plant.params) + w[:, t]
        torch.testing.assert_close(s, paths[:, t + 1], rtol=0, atol=1e-12)
    safe_lo, safe_hi = exact_bounds(plant)["safe"]
    assert (~((paths >= safe_lo) & (paths <= safe_hi)).all(-1)).any(-1).all()
    # boundary refinement: boxes holding both outcomes were split, so the partition is finer than the 8 x 8 cells
    # on both sides of the boundary
    cell = (r.boxes_hi - r.boxes_lo).prod(-1).max()
    smaller = (r.boxes_hi - r.boxes_lo).prod(-1) < cell / 2
    assert (smaller & r.falsified).any() and (smaller & r.certified).any()


def test_the_certified_verifier_writes_its_partition_and_counterexamples(tmp_path):
    from cocktail.experts import LinearController
    from cocktail.io import load_torch
    from cocktail.verify.reach import certify
    from cocktail.verify.run import verify_layers

    cfg = make_cfg("system=oscillator", "verifier=certified", "verifier.certified.cells=6",
                   "verifier.certified.max_splits=2", "verifier.invariant.cells=16")
    plant = ControlSystem(cfg.system, batch_size=1)
    layers = as_layers(LinearController(torch.tensor([[2.0, 3.0]], dtype=torch.float64)))
    out = verify_layers("k", layers, cfg, plant, tmp_path)["certified"]
    saved = load_torch(out["partition_file"])
    assert len(saved["boxes_low"]) == out["boxes"] and saved["certified"].dtype == torch.bool
    assert len(saved["counterexample_paths"]) == int(saved["falsified"].sum()) > 0  # one per falsified box
    assert saved["counterexample_paths"].shape[1:] == (plant.horizon + 1, 2)
    assert (tmp_path / "certified_k.png").stat().st_size > 0  # a 2-D plant's partition is drawn
    assert 0 < out["evaluation_states_certified"] <= 1 and out["certified_fraction_of_X0"] > 0.5
    # no simulations asked for: nothing falsified, no counterexample
    r = certify(layers, plant, 4, 20, max_splits=1, counterexamples=0)
    assert not r.falsified.any() and r.counterexample_paths.shape == (0, 21, 2)


def test_stated_bounds_are_used_exactly_not_their_float32_roundings():
    from cocktail.verify.reach import exact_bounds

    cfg = make_cfg("system=cartpole", "system.init.low=[-0.2,-0.2,-0.2,-0.2]")
    plant = ControlSystem(cfg.system, batch_size=1)
    assert plant.safe_high[2].item() > 0.209  # float32 rounds X up
    bounds = exact_bounds(plant)
    assert bounds["safe"][1][2].item() == 0.209 and bounds["init"][0][0].item() == -0.2


def test_max_generators_below_the_state_dimension_is_refused():
    from cocktail.config import ConfigError, validate

    with pytest.raises(ConfigError, match="verifier.reach.max_generators"):
        validate(make_cfg("system=threed", "verifier.reach.max_generators=2"))


@pytest.mark.parametrize("output", ["linear", "tanh"])
def test_polar_round_trip_matches_the_controller(output, tmp_path):
    from cocktail.verify.polar import read_polar, write_polar

    torch.manual_seed(0)
    spec = MLPSpec(3, 1, [16, 8], "tanh", output=output, out_scale=[10.0] if output == "tanh" else None)
    net = MLPController(spec)
    path = write_polar(as_layers(net), tmp_path / "k.polar")
    lines = path.read_text().split("\n")
    if output == "linear":
        assert lines[:8] == ["3", "1", "2", "16", "8", "tanh", "tanh", "Affine"]
    else:  # u_max * tanh(.): the scaling is one more (1-wide, affine) layer
        assert lines[:10] == ["3", "1", "3", "16", "8", "1", "tanh", "tanh", "tanh", "Affine"]
    layers = load_layers(path)  # any non-.onnx/.pt file is read as POLAR
    s = torch.rand(200, 3) - 0.5
    torch.testing.assert_close(forward(layers, s.double()).float(), net(s).detach(), atol=1e-5, rtol=0)
    assert read_polar(path)[0].in_features == 3
    (tmp_path / "bad.polar").write_text("3\n1\n")
    with pytest.raises(ArtefactError, match="truncated"):
        read_polar(tmp_path / "bad.polar")


REACH_AVOID = [  # (target low, high, when, expected verdict) for a stabilising linear feedback from [0.5, 0.6]^2
    ([-0.1, -0.1], [0.1, 0.1], "final", "Safe"),
    ([-0.2, -0.2], [0.2, 0.2], "any", "Safe"),
    ([1.5, 1.5], [2.0, 2.0], "any", "Unsafe"),   # never gets there
    ([-0.01, -0.01], [0.01, 0.01], "final", "Unsafe"),  # not yet there after 60 steps
]


@pytest.mark.parametrize("low, high, when, expected", REACH_AVOID)
def test_reach_avoid_verdicts_hold_on_10000_simulated_trajectories(low, high, when, expected):
    from cocktail.experts import LinearController
    from cocktail.verify.reach import Target, exact_bounds, sample_trajectories

    cfg = make_cfg("system=oscillator", "system.disturbance=[0.0,0.0]")
    plant = ControlSystem(cfg.system, batch_size=1)
    layers = as_layers(LinearController(torch.tensor([[2.0, 3.0]], dtype=torch.float64)))
    lo, hi = torch.tensor([0.5, 0.5], dtype=torch.float64), torch.tensor([0.6, 0.6], dtype=torch.float64)
    target = Target(torch.tensor(low, dtype=torch.float64), torch.tensor(high, dtype=torch.float64), when)
    r = reach(layers, plant, lo, hi, 60, max_splits=2, samples=10_000, target=target)
    assert r.verdict == expected
    safe_lo, safe_hi = exact_bounds(plant)["safe"]
    sims = sample_trajectories(layers, plant, lo, hi, 60, 10_000, seed=1)  # independent of the verifier's own
    holds = target.met(sims) & ((sims >= safe_lo) & (sims <= safe_hi)).all(-1).all(-1)
    if expected == "Safe":
        assert holds.all() and r.counterexample is None
    else:  # the counterexample is a real trajectory of the closed loop that violates the property
        assert not holds.all() and r.violation == "misses the target"
        assert not target.met(r.counterexample[None]).item()
        replay = sample_trajectories(layers, plant, r.counterexample[0], r.counterexample[0], 60, 1)[0]
        torch.testing.assert_close(replay, r.counterexample)


def test_reach_avoid_from_the_config_writes_the_counterexample(tmp_path):
    import json

    from cocktail.verify.run import verify_layers

    cfg = make_cfg("system=oscillator", "system.disturbance=[0.0,0.0]", "verifier=reach", "verifier.reach.steps=30",
                   "verifier.reach.init={low: [0.5, 0.5], high: [0.6, 0.6]}", "verifier.reach.samples=2000",
                   "verifier.reach.target={low: [1.5, 1.5], high: [2.0, 2.0]}", "verifier.reach.target_when=any",
                   "verifier.reach.max_splits=1")
    plant = ControlSystem(cfg.system, batch_size=1)
    from cocktail.experts import LinearController

    out = verify_layers("k", as_layers(LinearController(torch.tensor([[2.0, 3.0]]))), cfg, plant, tmp_path)["reach"]
    assert out["verdict"] == "Unsafe" and "reach" in out["property"]
    saved = json.loads((tmp_path / "counterexample_k.json").read_text())
    assert saved["violation"] == "misses the target" and len(saved["trajectory"]) == 31


def test_a_target_of_the_wrong_size_is_refused():
    from cocktail.config import ConfigError, validate

    with pytest.raises(ConfigError, match="verifier.reach.target"):
        validate(make_cfg("system=threed", "verifier.reach.target={low: [0, 0], high: [1, 1]}"))
    with pytest.raises(ConfigError, match="verifier.reach.target_when"):
        validate(make_cfg("system=threed", "verifier.reach.target_when=sometimes"))
    with pytest.raises(ConfigError, match="verifier.reach.tightness"):
        validate(make_cfg("system=threed", "verifier.reach.tightness=0.9"))


def ode_oscillator(*extra):
    cfg = make_cfg("system=oscillator", "system.dynamics=null", "system.ode=conftest.vdp_rhs", *extra)
    return cfg, ControlSystem(cfg.system, batch_size=1)


def exact_flow(plant, s, u, tau):
    """The ODE's flow over tau, to within ~1e-12: RK4 with 400 substeps in float64."""
    from cocktail.systems.ode import rk4_step

    return rk4_step(plant.rhs, s.double(), u.double(), tau, 400)


def test_an_ode_plant_is_simulated_with_rk4_substeps():
    _, plant = ode_oscillator()
    s, u = torch.tensor([[0.5, -0.3]]), torch.tensor([[2.0]])
    stepped = plant.next_state(s, u)
    torch.testing.assert_close(stepped.double(), exact_flow(plant, s, u, plant.tau), atol=1e-6, rtol=0)
    euler = s + plant.tau * plant.rhs(s, u)
    assert (stepped - euler).abs().max() > 1e-4  # really integrated, not one Euler step


@pytest.mark.parametrize("width", [0.02, 0.2, 1.0])
def test_the_flow_enclosure_contains_the_exact_flow(width):
    """10,000 sampled (state, control) pairs: the ODE's exact successor lies in the enclosure, and the enclosure
    is not much wider than the sampled successors."""
    from cocktail.systems.ode import flow_enclosure
    from cocktail.verify.affine import Affine

    _, plant = ode_oscillator()
    lo = torch.tensor([[0.3, -0.4]], dtype=torch.float64)
    hi = lo + width
    Z = Affine.from_box(lo, hi)
    u = Affine(torch.tensor([[1.0]], dtype=torch.float64), torch.zeros(1, 1, 2, dtype=torch.float64),
               torch.tensor([[0.5]], dtype=torch.float64))  # u in [0.5, 1.5], any value at any state
    out_lo, out_hi = flow_enclosure(plant.rhs, Z, u, plant.tau, 10).box()
    g = torch.Generator().manual_seed(0)
    s = lo + (hi - lo) * torch.rand(10_000, 2, generator=g, dtype=torch.float64)
    us = 0.5 + torch.rand(10_000, 1, generator=g, dtype=torch.float64)
    nxt = exact_flow(plant, s, us, plant.tau)
    assert (nxt >= out_lo).all() and (nxt <= out_hi).all()
    assert ((out_hi - out_lo) / (nxt.amax(0) - nxt.amin(0))).max() < 1.5


def test_reach_on_an_ode_plant_contains_the_exact_trajectories():
    from cocktail.experts import LinearController
    from cocktail.verify.reach import exact_bounds

    _, plant = ode_oscillator("system.disturbance=[0.0,0.0]")
    layers = as_layers(LinearController(torch.tensor([[2.0, 3.0]], dtype=torch.float64)))
    lo, hi = torch.tensor([0.5, 0.5], dtype=torch.float64), torch.tensor([0.6, 0.6], dtype=torch.float64)
    r = reach(layers, plant, lo, hi, 40, max_splits=0, samples=500)
    assert r.verdict == "Safe"
    g = torch.Generator().manual_seed(1)
    s = lo + (hi - lo) * torch.rand(10_000, 2, generator=g, dtype=torch.float64)
    u_lo, u_hi = exact_bounds(plant)["control"]
    for t in range(1, 41):
        u = (-(s @ torch.tensor([[2.0, 3.0]], dtype=torch.float64).T)).clamp(u_lo, u_hi)
        s = exact_flow(plant, s, u, plant.tau)
        h_lo, h_hi = r.hull(t)
        assert (s >= h_lo - 1e-12).all() and (s <= h_hi + 1e-12).all(), t


def test_a_plant_needs_exactly_one_of_dynamics_and_ode():
    from cocktail.config import ConfigError, validate

    with pytest.raises(ConfigError, match="exactly one of system.dynamics"):
        validate(make_cfg("system=oscillator", "system.ode=conftest.vdp_rhs"))
    with pytest.raises(ConfigError, match="exactly one of system.dynamics"):
        validate(make_cfg("system=oscillator", "system.dynamics=null"))


@pytest.mark.parametrize("number", [1, 2, 3, 4, 5, 6])
def test_the_reachnn_benchmark_plants_enclose_their_exact_flow(number):
    """The ReachNN benchmarks' plants (benchmarks/reachnn_benchmarks.py), on their own initial boxes and a control interval: the exact
    successors of 10,000 sampled (state, control) pairs lie in the flow enclosure."""
    from cocktail.systems.reachnn import BENCHMARKS

    b = BENCHMARKS[number - 1]
    plant = b.plant()
    lo, hi = (torch.tensor(v, dtype=torch.float64)[None] for v in (b.init_low, b.init_high))
    n = lo.shape[-1]
    u = Affine(torch.tensor([[0.2]], dtype=torch.float64), torch.zeros(1, 1, n, dtype=torch.float64),
               torch.tensor([[0.5]], dtype=torch.float64))  # u in [-0.3, 0.7]
    out_lo, out_hi = plant.enclose_step(Affine.from_box(lo, hi), u).box()
    g = torch.Generator().manual_seed(number)
    s = lo + (hi - lo) * torch.rand(10_000, n, generator=g, dtype=torch.float64)
    us = -0.3 + torch.rand(10_000, 1, generator=g, dtype=torch.float64)
    nxt = exact_flow(plant, s, us, plant.tau)
    assert (nxt >= out_lo).all() and (nxt <= out_hi).all()


@pytest.mark.parametrize("system", ["oscillator", "threed", "cartpole"])
def test_a_return_box_is_returned_to_by_10000_simulated_trajectories(system):
    """The return box's claim, re-checked: from 10,000 states of B (disturbance sampled), every trajectory stays in X
    and is inside B again after each of three periods. Cartpole's X is unbounded: no grid invariant set exists."""
    from cocktail.experts import LinearController, build_experts
    from cocktail.verify.reach import return_box, sample_trajectories

    cfg = make_cfg(f"system={system}", "expert=[lqr]")
    plant = ControlSystem(cfg.system, batch_size=1)
    if system == "oscillator":  # the disturbance needs a faster loop than the LQR of Q = I, R = I
        layers = as_layers(LinearController(torch.tensor([[2.0, 3.0]], dtype=torch.float64)))
    else:
        layers = as_layers(build_experts(cfg.expert, plant)["lqr"])
    box = return_box(layers, plant)
    assert box is not None
    sims = sample_trajectories(layers, plant, box.lo, box.hi, 3 * box.period, 10_000, seed=3)
    assert ((sims >= plant.safe_low.double()) & (sims <= plant.safe_high.double())).all()
    for k in (1, 2, 3):
        at = sims[:, k * box.period]
        assert ((at >= box.lo) & (at <= box.hi)).all(), k


def test_splitting_where_the_set_grows_meets_the_tightness_target_and_stays_sound():
    """verifier.reach.tightness: the initial box is split where the last set reaches past the simulated hull; the
    hull of the last sets ends within 1.5x the simulated hull's width, and every simulated state stays inside.
    Disturbance-free: with one, random disturbances never reach the worst case a sound set must contain."""
    from cocktail.experts import LinearController

    cfg = make_cfg("system=oscillator", "system.disturbance=[0.0,0.0]")
    plant = ControlSystem(cfg.system, batch_size=1)
    layers = as_layers(LinearController(torch.tensor([[2.0, 3.0]], dtype=torch.float64)))
    lo, hi = torch.tensor([0.5, 0.5], dtype=torch.float64), torch.tensor([1.5, 1.5], dtype=torch.float64)
    loose = reach(layers, plant, lo, hi, 30, max_splits=0)
    tight = reach(layers, plant, lo, hi, 30, max_splits=10, tightness=1.5)
    assert max(loose.tightness) > 1.5 >= max(tight.tightness)
    for t in range(31):
        h_lo, h_hi = tight.hull(t)
        assert (tight.simulated[:, t] >= h_lo - 1e-12).all() and (tight.simulated[:, t] <= h_hi + 1e-12).all()


@settings(max_examples=60, deadline=None)
@given(st.floats(-3, 3), st.floats(0.01, 3), st.floats(-2, 0), st.floats(0, 2), st.integers(0, 2**31 - 1))
def test_the_clip_enclosure_contains_the_clipped_values(centre, radius, low, high, seed):
    """clip(x, U) for 2,000 points of random affine forms (two symbols and a remainder) lies in the enclosure."""
    from cocktail.verify.reach import clip_enclosure

    g = torch.Generator().manual_seed(seed)
    G = (torch.rand(1, 1, 2, generator=g, dtype=torch.float64) * 2 - 1) * radius
    u = Affine(torch.tensor([[centre]], dtype=torch.float64), G, torch.tensor([[radius / 4]], dtype=torch.float64))
    lo_u, hi_u = torch.tensor([low], dtype=torch.float64), torch.tensor([high], dtype=torch.float64)
    out = clip_enclosure(u, lo_u, hi_u)
    eps = torch.rand(2000, 2, generator=g, dtype=torch.float64) * 2 - 1
    e = (torch.rand(2000, generator=g, dtype=torch.float64) * 2 - 1) * radius / 4
    x = centre + eps @ G[0, 0] + e
    y = x.clamp(low, high)
    # the enclosure as a function of the same symbols: c + G eps, within the remainder
    form = out.c[0, 0] + eps @ out.G[0, 0]
    assert ((y - form).abs() <= out.r[0, 0] + 1e-12).all()
