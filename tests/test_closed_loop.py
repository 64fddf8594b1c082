"""Training through the differentiable closed loop: the direct baseline and the refine stage."""

import math

import pytest
import torch
from conftest import make_cfg

from cocktail.closed_loop import NotDifferentiable, check_differentiable, train_closed_loop
from cocktail.config import ConfigError
from cocktail.context import Context
from cocktail.metrics import Scorer
from cocktail.nets import MLPController, MLPSpec
from cocktail.refine import stage_direct
from cocktail.systems import make_plant, validation_states
from cocktail.validate import validate

QUICK = ["direct.iterations=60", "direct.batch_size=256", "direct.eval_every=20", "eval.num_validation_states=200"]


def setup(*overrides):
    cfg = make_cfg("system=oscillator", *QUICK, *overrides)
    plant = make_plant(cfg.system, cfg.reward)
    select = Scorer(cfg.system, cfg.reward, validation_states(plant, cfg.eval), seed=0)
    torch.manual_seed(0)
    return cfg, plant, select, MLPController(MLPSpec(2, 1, [25]))


def test_direct_training_improves_on_validation_and_reports_what_it_returns():
    cfg, plant, select, start = setup()
    before = select(start)
    trained, card = train_closed_loop(start, plant, cfg.direct, select, "direct", progress=False)
    assert card["best"]["safe_rate"] > before["safe_rate"] + 0.2, (before, card["best"])
    assert select(trained) == card["best"]  # the card's numbers are those of the returned controller
    assert [h["iteration"] for h in card["history"]] == [0, 20, 40, 60]


def test_refinement_never_returns_something_worse_than_its_start():
    cfg, plant, select, start = setup("direct.lr=1e4")  # a step size that wrecks every iterate
    trained, card = train_closed_loop(start, plant, cfg.direct, select, "direct", progress=False)
    start_metrics = select(start)
    assert not (card["best"]["safe_rate"] < start_metrics["safe_rate"])
    assert all(torch.isfinite(p).all() for p in trained.parameters())
    if card["selected"] == "start":
        assert all(torch.equal(a, b) for a, b in zip(trained.state_dict().values(), start.state_dict().values(),
                                                      strict=True))


class OverflowingGradient(torch.autograd.Function):
    """The identity whose gradient is never finite (inf, or NaN where it is 0): what backpropagation through a long
    unstable loop gives (cartpole's paper mixture), a finite loss with an overflowing gradient."""

    @staticmethod
    def forward(ctx, x):
        return x.clone()

    @staticmethod
    def backward(ctx, grad):
        return grad * float("inf")


def test_a_step_whose_gradient_overflows_is_dropped_and_training_goes_on_validating():
    cfg, plant, select, start = setup("direct.iterations=40")

    class Blowup(torch.nn.Module):
        def __init__(self, net):
            super().__init__()
            self.net = net

        def forward(self, s):
            return OverflowingGradient.apply(self.net(s))

    trained, card = train_closed_loop(Blowup(start), plant, cfg.direct, select, "direct", progress=False)
    assert card["skipped_steps"] == 40
    assert [h["iteration"] for h in card["history"]] == [0, 20, 40]  # validated on time, though nothing was applied
    assert all(torch.equal(a, b) for a, b in zip(trained.net.state_dict().values(), start.state_dict().values(),
                                                  strict=True))  # no NaN reached the weights


def test_the_energy_term_lowers_the_energy():
    longer = ["direct.iterations=120", "direct.eval_every=40"]
    cfg, plant, select, start = setup(*longer)
    safety_only = make_cfg("system=oscillator", *QUICK, *longer, "direct.energy_weight=0").direct
    _, without = train_closed_loop(start, plant, safety_only, select, "a", progress=False)
    _, with_energy = train_closed_loop(start, plant, cfg.direct, select, "b", progress=False)
    assert with_energy["best"]["energy"] < without["best"]["energy"]


def test_a_tanh_output_direct_is_bounded_by_u_max_and_exports_its_squashing(tmp_path):
    """``direct.output=tanh``: u = u_max * tanh(net(s)); the saved controller keeps it, and its verifier layers end in
    Tanh and the scale, computing the same function."""
    from cocktail.methods import artefact
    from cocktail.nets import as_layers
    from cocktail.verify.bounds import forward

    cfg = make_cfg("system=oscillator", *QUICK, "direct.iterations=20", "direct.output=tanh", "direct.hidden=[16]")
    stage_direct(Context(cfg, tmp_path))
    net = MLPController.load(artefact(tmp_path, "direct"))
    u_max = make_plant(cfg.system).u_high.abs().max().item()
    s = 3 * torch.randn(256, 2, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        u = net(s)
        assert (u.abs() <= u_max + 1e-5).all() and net.out_scale.tolist() == [u_max]
        layers = as_layers(net)
        assert isinstance(layers[-2], torch.nn.Tanh)
        assert torch.allclose(forward(layers, s.double()), u.double(), atol=1e-4)  # float32 against float64


def test_a_plant_without_gradients_skips_the_closed_loop_stages(tmp_path):
    cfg = make_cfg("system=oscillator", "system.dynamics=conftest.numpy_oscillator", *QUICK)
    with pytest.raises(NotDifferentiable, match="oscillator"):
        check_differentiable(make_plant(cfg.system))
    out = stage_direct(Context(cfg, tmp_path))
    assert "cannot be differentiated" in out["skipped"] and not (tmp_path / "direct").exists()


@pytest.mark.parametrize("override, key", [("distill.dagger_rounds=-1", "distill.dagger_rounds"),
                                           ("distill.robust=fgsm", "distill.robust"),
                                           ("refine.adversarial=2", "refine.adversarial"),
                                           ("refine.lipschitz_budget=0", "refine.lipschitz_budget"),
                                           ("verifier.certified.parts=0", "verifier.certified.parts"),
                                           ("verifier.certified.parts=1000", "verifier.certified.parts")])
def test_bad_values_are_refused_naming_the_key(override, key):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        validate(make_cfg(override))


def test_closed_loop_gradients_are_finite_on_every_plant():
    from conftest import SYSTEMS

    for system in SYSTEMS:
        cfg = make_cfg(f"system={system}")
        plant = make_plant(cfg.system)
        check_differentiable(plant)
        assert math.isfinite(plant.u_scale)


def test_most_provable_prefers_the_certified_candidate_only_among_the_equally_safe():
    import torch

    from cocktail.metrics import equally_safe, pack_flags
    from cocktail.provable import most_provable

    def scored(unsafe: int, energy: float, certified: float) -> dict:
        flags = torch.arange(1000) >= unsafe
        return {"safe_rate": flags.float().mean().item(), "energy": energy, "certified": certified,
                "safe_states": pack_flags(flags), "same_safety_level": 0.05}

    net, lin = scored(0, 50.0, 0.0), scored(1, 70.0, 0.95)
    assert most_provable({"network": net, "linear": lin}, 0.003) == "linear"  # as safe, far more certified
    less_safe = scored(10, 70.0, 0.95)  # 10 states fewer, none more: a sign test's p = 2^-10
    assert most_provable({"network": net, "linear": less_safe}, 0.003) == "network"
    assert equally_safe({"network": net, "linear": less_safe}) == ["network"]
    # certified shares within the tolerance: the one selection rule (as safe, then energy) decides
    assert most_provable({"network": net, "linear": {**lin, "certified": 0.002}}, 0.003) == "network"
    assert most_provable({"network": {**net, "energy": 80.0}, "linear": {**lin, "certified": 0.002}}, 0.003) == "linear"


def test_the_linear_candidate_starts_at_the_plants_lqr_and_is_certified_on_cartpole():
    from cocktail.experts import lqr_controller
    from cocktail.provable import certified_share, linear_start

    cfg = make_cfg("system=cartpole")
    plant = make_plant(cfg.system, cfg.reward)
    start = linear_start(plant)
    s = torch.rand(32, 4) * 0.4 - 0.2
    torch.testing.assert_close(start(s), lqr_controller(plant, [], [])(s))
    states = torch.rand(100, 4, generator=torch.Generator().manual_seed(0)) * 0.4 - 0.2
    assert certified_share(start, plant, cfg.verifier, states, seed=0) == 1.0


@pytest.mark.parametrize("hidden", [[64], [8, 6]])
def test_the_lqr_network_is_the_lqr_with_every_neuron_active_where_the_lqr_goes(hidden):
    """On every state the LQR's trajectories from X0 visit, the network's output is the LQR's and none of its ReLUs
    is inactive (so a proof meets no relaxation gap there); a hidden layer narrower than the input is refused."""
    from cocktail.closed_loop import ClosedLoop
    from cocktail.experts import lqr_controller
    from cocktail.provable import lqr_network

    cfg = make_cfg("system=cartpole")
    plant = make_plant(cfg.system, cfg.reward)
    net, lqr = lqr_network(plant, hidden, seed=1), lqr_controller(plant, [], [])
    assert net.spec.hidden == hidden and net.spec.activation == "relu"
    loop = ClosedLoop(plant, 0.1, 20.0)
    s0 = plant.init.sample(256, torch.Generator().manual_seed(5))  # other states than the network's own samples
    loop.rollout(lqr, s0, torch.zeros(plant.horizon, 256, 4))
    visited = torch.cat([s0, loop.visited])
    torch.testing.assert_close(net(visited), lqr(visited), atol=1e-3, rtol=1e-4)
    h = visited
    for layer in net.net:
        h = layer(h)
        if isinstance(layer, torch.nn.Linear) and h.shape[-1] != 1:
            assert (h > 0).all(), "a neuron is inactive on a state the LQR visits"
    with pytest.raises(ValueError, match="hidden width"):
        lqr_network(plant, [3], seed=0)


def test_the_settling_term_is_larger_for_a_loop_that_does_not_come_to_rest():
    """Cartpole's LQR comes to rest; A_W's linearisation (a drifting cart, measured in docs/verification.md) does not,
    though both stay in X: the settling term tells them apart, the safety penalty does not."""
    from cocktail.closed_loop import ClosedLoop
    from cocktail.experts import lqr_controller

    cfg = make_cfg("system=cartpole")
    plant = make_plant(cfg.system, cfg.reward)
    loop = ClosedLoop(plant, 0.1, 20.0)
    s0 = torch.rand(64, 4, generator=torch.Generator().manual_seed(0)) * 0.2 - 0.1
    noise = torch.zeros(plant.horizon, 64, 4)
    drifting = torch.tensor([[-6.19, 30.2, 218.0, 97.8]])
    _, _, rests = loop.rollout(lqr_controller(plant, [], []), s0, noise)
    _, _, drifts = loop.rollout(lambda s: s @ drifting.T - 4.83, s0, noise)
    assert (rests >= 0).all() and rests.mean() < 0.5 * drifts.mean(), (rests.mean(), drifts.mean())


@pytest.mark.parametrize("exit_weight", [0.0, 2.0])
def test_the_rollouts_terms_are_those_of_the_trajectory_step_by_step_until_it_leaves_X(exit_weight):
    """The rollout sums its terms over the whole horizon at once; stepping the plant one state at a time gives the
    same penalty and energy, counting each trajectory up to and including the step that leaves X and nothing after,
    but the exit step's penalty once more for each step lost, times ``exit_weight``."""
    from cocktail.closed_loop import ClosedLoop

    cfg = make_cfg("system=cartpole")
    plant = make_plant(cfg.system, cfg.reward)
    loop = ClosedLoop(plant, 0.1, 20.0, exit_weight=exit_weight)
    g = torch.Generator().manual_seed(0)
    s0, noise = torch.rand(32, 4, generator=g) * 0.4 - 0.2, (torch.rand(plant.horizon, 32, 4, generator=g) - 0.5) * 0.01
    gain = torch.tensor([[1.0, 2.0, 30.0, 5.0]])  # some trajectories stay in X, some leave it early
    penalty, energy, _ = loop.rollout(lambda s: s @ gain.T, s0, noise)
    expected_penalty, expected_energy, exits = torch.zeros(32), torch.zeros(32), torch.full((32,), -1)
    for i in range(32):
        s = s0[i : i + 1]
        for t in range(plant.horizon):
            u = plant.clip_control(s @ gain.T)
            s = plant.next_state(s, u, noise[t, i : i + 1])
            expected_penalty[i] += loop.penalty(s)[0]
            expected_energy[i] += u.abs().sum() / plant.u_scale
            if not plant.in_safe_set(s).all():
                exits[i] = t
                expected_penalty[i] += exit_weight * (plant.horizon - 1 - t) * loop.penalty(s)[0]
                break
    assert (exits >= 0).any() and (exits < 0).any(), exits  # both kinds are tested
    torch.testing.assert_close(penalty, expected_penalty, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(energy, expected_energy, rtol=1e-5, atol=1e-6)


def test_a_truncated_rollout_backpropagates_through_at_most_truncate_steps():
    """With ``truncate=k`` the losses after step k no longer reach the initial state: its gradient is that of the
    first k steps alone, while the losses themselves are those of the whole horizon."""
    from cocktail.closed_loop import ClosedLoop

    cfg = make_cfg("system=cartpole")
    plant = make_plant(cfg.system, cfg.reward)
    g = torch.Generator().manual_seed(0)
    s0, noise = torch.rand(16, 4, generator=g) * 0.4 - 0.2, torch.zeros(plant.horizon, 16, 4)
    gain = torch.tensor([[1.0, 2.0, 30.0, 5.0]])
    controller = lambda s: s @ gain.T  # noqa: E731

    def grad(loop, steps):
        s = s0.clone().requires_grad_()
        penalty, energy, _ = loop.rollout(controller, s, noise[:steps])
        (penalty + energy).sum().backward()
        return penalty.detach(), s.grad

    full_penalty, full = grad(ClosedLoop(plant, 0.1, 20.0), plant.horizon)
    truncated_penalty, truncated = grad(ClosedLoop(plant, 0.1, 20.0, truncate=10), plant.horizon)
    _, first_ten = grad(ClosedLoop(plant, 0.1, 20.0), 10)
    torch.testing.assert_close(truncated_penalty, full_penalty)
    torch.testing.assert_close(truncated, first_ten)
    assert not torch.allclose(full, first_ten)  # the later steps do matter without truncation


@pytest.mark.parametrize("setting", ["mix_gradient.truncate=0", "refine.stability_weight=-1",
                                     "direct.stability_frac=0", "direct.exit_weight=-1"])
def test_closed_loop_settings_out_of_range_are_refused_by_name(setting):
    with pytest.raises(ConfigError, match=setting.split("=")[0].replace(".", r"\.")):
        validate(make_cfg("system=cartpole", setting))


def test_relu_instability_is_how_far_each_hyperplane_cuts_the_boxes():
    """One ReLU, s -> relu(s - b), on boxes [s - 0.1, s + 0.1]: a hyperplane through the box's centre cuts it by its
    half-range (1), one a quarter-width off centre by half of it, one outside the box not at all."""
    from torch import nn

    from cocktail.closed_loop import relu_instability

    net = nn.Sequential(nn.Linear(1, 3), nn.ReLU(), nn.Linear(3, 1))
    with torch.no_grad():
        net[0].weight.fill_(1.0)
        net[0].bias.copy_(torch.tensor([0.0, -0.05, -0.5]))
    shares = [relu_instability(net, torch.zeros(1, 1), torch.tensor([0.1])).item()]
    torch.testing.assert_close(shares[0], (1.0 + 0.5 + 0.0) / 3)
    with torch.no_grad():
        net[0].bias.fill_(-0.5)  # every hyperplane outside the box: stable, nothing to penalise
    assert relu_instability(net, torch.zeros(1, 1), torch.tensor([0.1])).item() == 0.0


def test_the_stability_term_makes_the_relus_stable_along_the_trajectories():
    """Trained with the term, a ReLU controller's hyperplanes cut less of the boxes around its own validation
    trajectories than trained without it (the same start, seed and budget); its validation cards carry the measure."""
    from cocktail.closed_loop import ClosedLoop, relu_instability

    cfg, plant, select, start = setup("direct.stability_weight=10", "direct.stability_frac=0.5")
    radius = 0.5 * plant.attack_scale

    def along_trajectories(controller):
        loop = ClosedLoop(plant, 0.1, 20.0)
        with torch.no_grad():
            loop.rollout(controller, select.states, torch.zeros(plant.horizon, *select.states.shape))
            return relu_instability(controller.net, loop.visited, radius).item()

    plain, plain_card = train_closed_loop(start, plant, setup()[0].direct, select, "direct", progress=False)
    stable, card = train_closed_loop(start, plant, cfg.direct, select, "direct", progress=False)
    assert "relu_instability" not in plain_card["best"] and "relu_instability" in card["best"]
    assert along_trajectories(stable) < 0.85 * along_trajectories(plain), (along_trajectories(stable),
                                                                           along_trajectories(plain))
    torch.testing.assert_close(card["best"]["relu_instability"], along_trajectories(stable))


def test_among_equally_safe_and_as_cheap_candidates_the_most_stable_relus_win():
    from cocktail.metrics import choose

    a = {"safe_rate": 1.0, "energy": 12.0, "relu_instability": 0.04, "safe_states": "8:ff", "same_safety_level": 0.05}
    b = {**a, "safe_rate": 0.875, "energy": 12.1, "relu_instability": 0.01, "safe_states": "8:fe"}  # one state less
    assert choose({"a": a, "b": b}) == "b"
    assert choose({"a": {**a, "relu_instability": 0.0}, "b": b}) == "a"
    assert choose({"a": a, "b": {**b, "energy": 20.0}}) == "a"  # not as cheap: energy still comes first


def test_saveable_states_drop_only_proved_states_and_ask_the_plants_proof_only_where_the_controller_fails(monkeypatch):
    """threed has its own LP proof (system.unsaveable): saveable_states keeps every state the controller saves, drops
    every state intervals prove, asks the LP only of the others, and the LP drops more than intervals do."""
    import cocktail.systems.threed as threed
    from cocktail.closed_loop import saveable_states
    from cocktail.config import ZOO
    from cocktail.systems import sample_box
    from cocktail.verify.reach import unsaveable

    plant = make_plant(make_cfg("system=threed").system)
    expert = MLPController.load(ZOO / "threed" / "ddpg_a.pt").eval()
    states = sample_box(plant.init_low, plant.init_high, 300, torch.Generator().manual_seed(0))
    asked = []
    lp = threed.unsaveable
    monkeypatch.setattr(threed, "unsaveable", lambda p, s: asked.append(len(s)) or lp(p, s))
    kept = saveable_states(plant, states, expert)
    with torch.no_grad():
        s, saved = states, torch.ones(len(states), dtype=torch.bool)
        for _ in range(plant.horizon):
            s = plant.next_state(s, plant.clip_control(expert(s)))
            saved &= plant.in_safe_set(s)[..., 0]
    intervals = unsaveable(plant, states)
    as_rows = lambda t: {tuple(r) for r in t.tolist()}  # noqa: E731
    assert as_rows(states[saved]) <= as_rows(kept)  # a saved state is never dropped
    assert not as_rows(states[intervals]) & as_rows(kept)
    assert asked == [int((~intervals & ~saved).sum())]  # the LP saw only what neither settled
    assert len(kept) < int((~intervals).sum())  # and it proved more than intervals


def test_the_pool_s_proof_is_read_back_for_the_same_states_and_a_broken_one_is_made_again(monkeypatch, tmp_path):
    """saveable_states with a cache: the second trainer to draw the same pool asks no LP; other states, or a corrupt
    file, are proved again."""
    import cocktail.systems.threed as threed
    from cocktail.closed_loop import saveable_states
    from cocktail.systems import sample_box

    plant = make_plant(make_cfg("system=threed").system)
    states = sample_box(plant.init_low, plant.init_high, 24, torch.Generator().manual_seed(1))
    asked, lp = [], threed.unsaveable
    monkeypatch.setattr(threed, "unsaveable", lambda p, s: asked.append(len(s)) or lp(p, s))
    first = saveable_states(plant, states, cache=tmp_path)
    assert asked and torch.equal(saveable_states(plant, states, cache=tmp_path), first) and len(asked) == 1
    saveable_states(plant, states[:12], cache=tmp_path)
    assert len(asked) == 2  # other states: another proof, another file
    for path in tmp_path.iterdir():
        path.write_bytes(b"not a checkpoint")
    assert torch.equal(saveable_states(plant, states, cache=tmp_path), first) and len(asked) == 3


def test_saveable_only_trains_on_the_pool(monkeypatch):
    """With saveable_only, every training batch is drawn from saveable_states' pool, not from X0."""
    import cocktail.closed_loop as closed_loop

    cfg, plant, select, start = setup("direct.iterations=3", "direct.saveable_only=true", "direct.saveable_pool=64")
    the_state = torch.tensor([[0.1, -0.2]])
    monkeypatch.setattr(closed_loop, "saveable_states", lambda p, s, *w, cache=None: the_state)
    seen = []
    rollout = closed_loop.ClosedLoop.rollout
    monkeypatch.setattr(closed_loop.ClosedLoop, "rollout",
                        lambda self, c, s0, *a, **k: seen.append(s0.clone()) or rollout(self, c, s0, *a, **k))
    train_closed_loop(start, plant, cfg.direct, select, "direct", progress=False)
    training = [s for s in seen if len(s) == cfg.direct.batch_size]
    assert len(training) == 3 and all((s == the_state).all() for s in training)


def test_a_pool_with_no_saveable_state_is_refused(monkeypatch):
    import cocktail.closed_loop as closed_loop

    cfg, plant, select, start = setup("direct.iterations=2", "direct.saveable_only=true", "direct.saveable_pool=16")
    monkeypatch.setattr(closed_loop, "saveable_states", lambda p, s, *w, cache=None: s[:0])
    with pytest.raises(ValueError, match="all 16 states of the saveable_only pool are proved unsaveable"):
        train_closed_loop(start, plant, cfg.direct, select, "direct", progress=False)
