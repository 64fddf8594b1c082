"""Proofs over X0: invariant sets, return boxes and the certified safe rate, re-simulated."""

import pytest
import torch
from conftest import job, make_cfg
from torch import nn

from cocktail.nets import as_layers
from cocktail.systems import ControlSystem
from cocktail.verify.bounds import forward
from cocktail.verify.certify import invariant_set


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


def test_certified_boxes_are_safe_on_every_simulated_trajectory():
    """Every verdict re-checked: 10,000+ trajectories from the certified boxes never leave X."""
    from cocktail.experts import LinearController
    from cocktail.verify.certify import certify, invariant_set
    from cocktail.verify.sets import exact_bounds
    from cocktail.verify.simulate import sample_trajectories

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
    from cocktail.verify.certify import certify
    from cocktail.verify.run import verify_layers

    cfg = make_cfg("system=oscillator", "verifier=certified", "verifier.certified.cells=6",
                   "verifier.certified.max_splits=2", "verifier.invariant.cells=16")
    plant = ControlSystem(cfg.system, batch_size=1)
    layers = as_layers(LinearController(torch.tensor([[2.0, 3.0]], dtype=torch.float64)))
    out = verify_layers(layers, plant, cfg.verifier, job(cfg, plant, tmp_path))["certified"]
    saved = load_torch(out["partition_file"])
    assert len(saved["boxes_low"]) == out["boxes"] and saved["certified"].dtype == torch.bool
    assert len(saved["counterexample_paths"]) == int(saved["falsified"].sum()) > 0  # one per falsified box
    assert saved["counterexample_paths"].shape[1:] == (plant.horizon + 1, 2)
    assert (tmp_path / "certified_k.png").stat().st_size > 0  # a 2-D plant's partition is drawn
    assert 0 < out["evaluation_states_certified"] <= 1 and out["certified_fraction_of_X0"] > 0.5
    # no simulations asked for: nothing falsified, no counterexample
    r = certify(layers, plant, 4, 20, max_splits=1, counterexamples=0)
    assert not r.falsified.any() and r.counterexample_paths.shape == (0, 21, 2)


@pytest.mark.parametrize("system", ["oscillator", "threed", "cartpole"])
def test_a_return_box_is_returned_to_by_10000_simulated_trajectories(system):
    """The return box's claim, re-checked: from 10,000 states of B (disturbance sampled), every trajectory stays in X
    and is inside B again after each of three periods. Cartpole's X is unbounded: no grid invariant set exists."""
    from cocktail.experts import LinearController, build_experts
    from cocktail.verify.certify import return_box
    from cocktail.verify.simulate import sample_trajectories

    cfg = make_cfg(f"system={system}", "expert=[lqr]")
    plant = ControlSystem(cfg.system, batch_size=1)
    if system == "oscillator":  # the disturbance needs a faster loop than the LQR of Q = I, R = I
        layers = as_layers(LinearController(torch.tensor([[2.0, 3.0]], dtype=torch.float64)))
    else:
        layers = as_layers(build_experts(cfg.expert, plant)["lqr"])
    box = return_box(layers, plant, 400)
    assert box is not None and box.returns
    sims = sample_trajectories(layers, plant, box.lo, box.hi, 3 * box.period, 10_000, seed=3)
    assert ((sims >= plant.safe_low.double()) & (sims <= plant.safe_high.double())).all()
    for k in (1, 2, 3):
        at = sims[:, k * box.period]
        assert ((at >= box.lo) & (at <= box.hi)).all(), k


def test_a_box_that_does_not_return_holds_for_the_certificates_horizon_only():
    """Where the sets do not come back to B within the certificate's steps (here 3), B is still an absorber for a
    certificate of 3 steps if they stay in X that long: 10,000 re-simulated trajectories from B do."""
    from cocktail.experts import build_experts
    from cocktail.verify.certify import return_box
    from cocktail.verify.simulate import sample_trajectories

    cfg = make_cfg("system=cartpole", "expert=[lqr]")
    plant = ControlSystem(cfg.system, batch_size=1)
    layers = as_layers(build_experts(cfg.expert, plant)["lqr"])
    box = return_box(layers, plant, 3)
    assert box is not None and not box.returns and box.period == 3
    sims = sample_trajectories(layers, plant, box.lo, box.hi, 3, 10_000, seed=3)
    assert ((sims >= plant.safe_low.double()) & (sims <= plant.safe_high.double())).all()
    assert not ((sims[:, -1] >= box.lo) & (sims[:, -1] <= box.hi)).all(-1).all()  # indeed not all back in B


def attacked_paths(layers, plant, s, steps, attack, adversarial, generator):
    """Closed-loop paths from ``s`` under an observation attack within ``attack``: random corners of the box, or, with
    ``adversarial``, one sign-gradient step per step that pushes the next state toward X's boundary (the largest
    normalised distance from X's centre)."""
    centre, half = (plant.safe_high + plant.safe_low).double() / 2, (plant.safe_high - plant.safe_low).double() / 2
    bounded = half.isfinite()
    paths = [s]
    for _ in range(steps):
        if adversarial:
            delta = torch.zeros_like(s, requires_grad=True)
            nxt = plant.dynamics(s, plant.clip_control(forward(layers, s + delta)), plant.tau, **plant.params)
            reach = ((nxt - centre).abs() / torch.where(bounded, half, 1.0))[:, bounded].max(-1).values
            (grad,) = torch.autograd.grad(reach.sum(), delta)
            delta = attack * grad.sign()
        else:
            delta = torch.sign(torch.rand(s.shape, generator=generator, dtype=s.dtype) - 0.5) * attack
        w = (torch.rand(s.shape, generator=generator, dtype=s.dtype) * 2 - 1) * plant.disturbance.double()
        with torch.no_grad():
            s = plant.dynamics(s, plant.clip_control(forward(layers, s + delta)), plant.tau, **plant.params) + w
        paths.append(s)
    return torch.stack(paths, 1)


def test_boxes_certified_under_attack_are_safe_under_random_and_adversarial_attacks():
    """The certificate under attack re-checked: from the boxes certified at eps 0.05, trajectories under random and
    gradient attacks within the budget (and the disturbance) never leave X; the attacked certificate is no larger
    than the clean one, and every attacked counterexample replays with its perturbation inside the budget."""
    from cocktail.experts import LinearController
    from cocktail.verify.certify import certify, invariant_set

    cfg = make_cfg("system=oscillator")
    plant = ControlSystem(cfg.system, batch_size=1)
    layers = as_layers(LinearController(torch.tensor([[2.0, 3.0]], dtype=torch.float64)))
    attack = 0.05 * plant.attack_scale.double()
    clean = certify(layers, plant, 8, plant.horizon, max_splits=2, absorbers=(invariant_set(layers, plant, 32),),
                    counterexamples=8)
    inv = invariant_set(layers, plant, 32, attack=attack)
    r = certify(layers, plant, 8, plant.horizon, max_splits=2, absorbers=(inv,), counterexamples=8, attack=attack)
    assert 0.3 < r.certified_fraction <= clean.certified_fraction
    lo, hi = r.boxes_lo[r.certified], r.boxes_hi[r.certified]
    g = torch.Generator().manual_seed(0)
    s = lo + (hi - lo) * torch.rand((len(lo), plant.state_dim), generator=g, dtype=torch.float64)
    s = torch.cat([s, lo, hi])  # interior points and corners of every certified box
    for adversarial in (False, True):
        paths = attacked_paths(layers, plant, s, plant.horizon, attack, adversarial, g)
        assert ((paths >= plant.safe_low.double()) & (paths <= plant.safe_high.double())).all(), adversarial
    paths, wd = r.counterexample_paths, r.counterexample_disturbances
    assert len(paths) == int(r.falsified.sum()) > 0 and wd.shape[-1] == 2 * plant.state_dim
    w, delta = wd[..., :2], wd[..., 2:]
    assert (w.abs() <= plant.disturbance.double()).all() and (delta.abs() <= attack + 1e-12).all()
    x = paths[:, 0]
    for t in range(plant.horizon):
        u = plant.clip_control(forward(layers, x + delta[:, t]))
        x = plant.dynamics(x, u, plant.tau, **plant.params) + w[:, t]
        torch.testing.assert_close(x, paths[:, t + 1], rtol=0, atol=1e-12)


def test_an_attacked_linear_loop_is_enclosed_exactly():
    """For a linear plant and controller, s' = M s + B K delta with M = A + B K, the attacked reachable set is a
    zonotope: its half-widths at step t are |M^t| r0 + sum_k |M^k B K| a. The verifier's sets must equal it (no
    reduction at this generator budget), so the attack's control error moves the state along B alone; an interval
    remainder would box it into every component and grow far beyond (0 % of cartpole certified at eps 0.05)."""
    from cocktail.experts import LinearController
    from cocktail.verify.reach import propagate

    cfg = make_cfg("system=oscillator", "system.dynamics=conftest.double_integrator", "system.disturbance=[0.0,0.0]")
    plant = ControlSystem(cfg.system, batch_size=1)
    K = torch.tensor([[-0.5, -1.25]], dtype=torch.float64)
    layers = as_layers(LinearController(-K))  # LinearController(gain) applies u = -gain s
    attack, tau, steps = torch.tensor([0.05, 0.02], dtype=torch.float64), float(cfg.system.tau), 30
    A = torch.tensor([[1.0, tau], [0.0, 1.0]], dtype=torch.float64)
    B = torch.tensor([[tau**2 / 2], [tau]], dtype=torch.float64)
    M, lo, hi = A + B @ K, torch.tensor([[0.1, -0.2]], dtype=torch.float64), torch.tensor([[0.2, 0.1]], dtype=torch.float64)
    boxes, _ = propagate(layers, plant, lo, hi, steps, max_generators=4 * steps + 2, attack=attack)
    c, G, from_attack = (lo + hi)[0] / 2, torch.diag((hi - lo)[0] / 2), torch.zeros(2, dtype=torch.float64)
    for t in range(steps):
        from_attack = from_attack + (torch.linalg.matrix_power(M, t) @ B @ K).abs() @ attack
        Mt = torch.linalg.matrix_power(M, t + 1)
        half = (Mt @ G).abs().sum(-1) + from_attack
        torch.testing.assert_close(boxes[t + 1][0][0], Mt @ c - half, rtol=0, atol=1e-12)
        torch.testing.assert_close(boxes[t + 1][1][0], Mt @ c + half, rtol=0, atol=1e-12)


def test_the_certified_verifier_tries_each_attack_budget_on_the_boxes_certified_under_the_one_below(tmp_path):
    from cocktail.experts import LinearController
    from cocktail.verify.run import verify_layers

    cfg = make_cfg("system=oscillator", "verifier=certified", "verifier.certified.cells=6",
                   "verifier.certified.max_splits=2", "verifier.invariant.cells=16", "verifier.certified.eps=[0.1,0.05]")
    plant = ControlSystem(cfg.system, batch_size=1)
    layers = as_layers(LinearController(torch.tensor([[2.0, 3.0]], dtype=torch.float64)))
    out = verify_layers(layers, plant, cfg.verifier, job(cfg, plant, tmp_path))["certified"]
    small, large = out["under_attack"]["0.05"], out["under_attack"]["0.1"]
    shares = [large["certified_fraction_of_X0"], small["certified_fraction_of_X0"], out["certified_fraction_of_X0"]]
    assert 0 < shares[0] and shares == pytest.approx(sorted(shares), abs=1e-12)  # volumes summed in other orders
    assert large["falsified_fraction_of_X0"] >= small["falsified_fraction_of_X0"] >= out["falsified_fraction_of_X0"]
    assert small["tried"] == "the boxes certified without attack" and large["tried"] == "the boxes certified at eps 0.05"
    assert small["certified_fraction_of_X0"] + small["falsified_fraction_of_X0"] <= 1 + 1e-12
    assert (tmp_path / "certified_k_eps0.05.pt").is_file() and (tmp_path / "certified_k_eps0.1.png").is_file()
    # a controller certified nowhere without attack is certified nowhere under it, without another proof attempt
    unstable = as_layers(LinearController(torch.tensor([[-5.0, -5.0]], dtype=torch.float64)))
    out = verify_layers(unstable, plant, cfg.verifier, job(cfg, plant, tmp_path))["certified"]
    assert out["certified_fraction_of_X0"] == 0
    assert all(a["certified_fraction_of_X0"] == 0 and a["tried"].startswith("nothing") and
               a["falsified_fraction_of_X0"] == out["falsified_fraction_of_X0"] for a in out["under_attack"].values())


def test_a_box_whose_centre_fails_under_attack_is_not_split():
    """Where the attack alone defeats the proof (a budget so large that no box's centre, a set of zero width, is
    proved), halving the boxes cannot help: the verifier stops after one round instead of splitting for nothing, and
    certifies nothing. Under a small budget the same boxes are split and certified as before."""
    from cocktail.experts import LinearController
    from cocktail.verify.certify import certify

    cfg = make_cfg("system=oscillator")
    plant = ControlSystem(cfg.system, batch_size=1)
    layers = as_layers(LinearController(torch.tensor([[2.0, 3.0]], dtype=torch.float64)))
    hopeless = certify(layers, plant, 4, plant.horizon, max_splits=3, counterexamples=0,
                       attack=0.8 * plant.attack_scale.double())
    assert hopeless.rounds == 1 and hopeless.certified_fraction == 0 and len(hopeless.boxes_lo) == 16
    small = certify(layers, plant, 4, plant.horizon, max_splits=3, counterexamples=0,
                    attack=0.01 * plant.attack_scale.double())
    assert small.rounds > 1 and small.certified_fraction > 0


def test_a_failing_box_is_halved_along_the_initial_dimension_that_reaches_furthest_out_of_X():
    """On a linear loop the set at step t is M^t (c + G e) exactly, so the influence of initial dimension i where the
    set leaves X is the sum of |(M^t G)_{j i}| over the coordinates j out of X: what ``propagate`` reports, and what
    the bisection then halves (a box that is proved reports none)."""
    from cocktail.experts import LinearController
    from cocktail.verify.reach import bisect, propagate
    from cocktail.verify.sets import inside_X

    cfg = make_cfg("system=oscillator", "system.dynamics=conftest.double_integrator", "system.disturbance=[0.0,0.0]")
    plant = ControlSystem(cfg.system, batch_size=1)
    K = torch.tensor([[-0.5, -1.25]], dtype=torch.float64)
    layers = as_layers(LinearController(-K))
    tau, steps = float(cfg.system.tau), 40
    M = torch.tensor([[1.0, tau], [0.0, 1.0]], dtype=torch.float64) + torch.tensor([[tau**2 / 2], [tau]],
                                                                                  dtype=torch.float64) @ K
    # the first box leaves X at once, by its position: its wider velocity has had one step to move it; the second
    # rests near the origin
    lo = torch.tensor([[1.7, 1.0], [-0.01, -0.01]], dtype=torch.float64)
    hi = torch.tensor([[1.95, 2.0], [0.01, 0.01]], dtype=torch.float64)
    influence = torch.zeros_like(lo)
    boxes, ok = propagate(layers, plant, lo, hi, steps, max_generators=200, influence=influence)
    assert ok.tolist() == [False, True] and influence[1].eq(0).all()
    t = next(t for t, (b_lo, b_hi) in enumerate(boxes) if not inside_X(plant, b_lo[:1], b_hi[:1]).item())
    b_lo, b_hi = boxes[t][0][0], boxes[t][1][0]
    out = (b_lo < plant.safe_low.double()) | (b_hi > plant.safe_high.double())
    reach = (torch.linalg.matrix_power(M, t) @ torch.diag((hi - lo)[0] / 2)).abs()
    torch.testing.assert_close(influence[0], reach[out].sum(0), rtol=1e-9, atol=1e-12)
    halves_lo, halves_hi = bisect(lo[:1], hi[:1], influence[:1])
    halved = ((halves_hi - halves_lo)[0] < (hi - lo)[0] - 1e-12).nonzero().item()
    assert halved == influence[0].argmax().item() and halved != (hi - lo)[0].argmax().item()


def test_each_part_of_X0_is_proved_alone_and_the_parts_share_the_grid_and_the_box_budget():
    """A part's result depends on its own cells only (so the side lane can prove it); the parts cover the grid's
    cells exactly once, and together they certify what their boxes certify."""
    from cocktail.experts import LinearController
    from cocktail.verify.certify import certified_parts, grid_parts

    cfg = make_cfg("system=oscillator", "verifier.certified.cells=6", "verifier.certified.max_splits=3",
                   "verifier.invariant.cells=8", "verifier.certified.parts=3")
    plant = ControlSystem(cfg.system, batch_size=1)
    layers = as_layers(LinearController(torch.tensor([[2.0, 3.0]], dtype=torch.float64)))
    whole = certified_parts(layers, plant, cfg.verifier)
    alone = certified_parts(layers, plant, cfg.verifier, which=[2])
    assert whole.parts == [0, 1, 2] and alone.parts == [2]
    for key in ("boxes_lo", "boxes_hi", "certified", "falsified"):
        assert torch.equal(getattr(alone.results[0], key), getattr(whole.results[2], key))
    cells = grid_parts(plant, 6, 3)
    assert [len(lo) for lo, _ in cells] == [12, 12, 12]
    assert len(torch.cat([lo for lo, _ in cells]).unique(dim=0)) == 36
    r = whole.result
    volume = (r.boxes_hi - r.boxes_lo).prod(-1) / (plant.init_high - plant.init_low).double().prod()
    assert r.certified_fraction == pytest.approx(volume[r.certified].sum().item())
    assert 0.5 < r.certified_fraction and volume.sum().item() == pytest.approx(1.0)
    assert r.rounds == max(p.rounds for p in whole.results) > 1


def test_the_invariant_grid_is_capped_and_stepped_within_the_memory_budget():
    """max_cells lowers the cells per dimension (32^2 -> 22^2 under 500 cells); a tiny memory budget steps the cells
    in many batches and finds the same set as one batch."""
    from cocktail.verify.reach import memory_budget

    plant = ControlSystem(make_cfg("system=oscillator").system, batch_size=1)
    lin = nn.Linear(2, 1).double()
    with torch.no_grad():
        lin.weight.copy_(torch.tensor([[-4.0, -6.0]]))
        lin.bias.zero_()
    capped = invariant_set([lin], plant, cells_per_dim=32, max_cells=500)
    assert capped.cells.shape == (22, 22)
    whole = invariant_set([lin], plant, cells_per_dim=16)
    with memory_budget(1e-4):  # ~100 kB: a few boxes a batch
        batched = invariant_set([lin], plant, cells_per_dim=16)
    assert torch.equal(whole.cells, batched.cells) and whole.area_fraction > 0.2


def test_x0_grid_has_fewer_cells_a_dimension_in_more_dimensions():
    """verifier.certified.max_cells (1296) keeps X0's grid at 16^2 in 2-D and cuts it to 10^3, 6^4 and 3^6 cells:
    the boxes tile X0 exactly, dealt into the parts without loss."""
    from cocktail.verify.certify import cells_per_dimension, grid_parts

    cap = make_cfg("system=oscillator").verifier.certified.max_cells
    assert [cells_per_dimension(16, n, cap) for n in (2, 3, 4, 6)] == [16, 10, 6, 3]
    assert cells_per_dimension(16, 4, None) == 16
    plant = ControlSystem(make_cfg("system=double_pendulum").system, batch_size=1)
    parts = grid_parts(plant, 16, 2, cap)
    lo, hi = torch.cat([p[0] for p in parts]), torch.cat([p[1] for p in parts])
    assert len(lo) == 6**4 and [len(p[0]) for p in parts] == [648, 648]
    torch.testing.assert_close((hi - lo).prod(-1).sum(), (plant.init_high - plant.init_low).double().prod())
