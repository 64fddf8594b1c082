import json

import numpy as np
import pytest
import torch
from conftest import SYSTEMS, eval_scorer, make_cfg

from cocktail.config import ZOO, ConfigError
from cocktail.experts import PolynomialController, build_expert, lqr_gain
from cocktail.experts.ddpg import expert_reward, train_ddpg
from cocktail.experts.imported import onnx_expert
from cocktail.export import export_onnx
from cocktail.io import ArtefactError
from cocktail.nets import MLPController, MLPSpec
from cocktail.systems import ControlSystem, make_plant
from cocktail.validate import validate
from cocktail.verify.lipschitz import controller_spectral_product


def ddpg_plant(cfg, name):
    train = cfg.expert[name].train
    return make_plant(cfg.system, expert_reward(cfg.reward, train), train.num_envs, train.seed)


def plant_of(system):
    cfg = make_cfg(f"system={system}")
    return cfg, ControlSystem(cfg.system, batch_size=1, reward=cfg.reward)


def random_mlp(plant, tmp_path):
    torch.manual_seed(0)
    net = MLPController(MLPSpec(plant.state_dim, plant.control_dim, [16, 16], "tanh", "tanh", plant.u_high.tolist()))
    return net, net.save(tmp_path / "net.pt")


def check_expert(expert, plant, differentiable):
    states = torch.randn(7, plant.state_dim, requires_grad=True)
    u = expert(states)
    assert u.shape == (7, plant.control_dim) and u.dtype == torch.float32
    assert expert.differentiable is differentiable
    if differentiable:
        (grad,) = torch.autograd.grad(u.sum(), states)
        assert grad.shape == states.shape and grad.abs().sum() > 0


@pytest.mark.parametrize("system", SYSTEMS)
def test_mlp_expert(system, tmp_path):
    cfg, plant = plant_of(system)
    net, path = random_mlp(plant, tmp_path)
    expert = build_expert("e", make_cfg(f"system={system}", "expert=[ddpg_a]", f"expert.ddpg_a.path={path}").expert.ddpg_a, plant)
    check_expert(expert, plant, True)
    s = torch.randn(4, plant.state_dim)
    assert torch.equal(expert(s), net(s))


@pytest.mark.parametrize("system", SYSTEMS)
def test_onnx_expert_matches_torch(system, tmp_path):
    cfg, plant = plant_of(system)
    net, _ = random_mlp(plant, tmp_path)
    path = export_onnx(net, plant.state_dim, tmp_path / "net.onnx")
    expert = build_expert("o", make_cfg(f"system={system}", "expert=[onnx]", f"expert.onnx.path={path}").expert.onnx, plant)
    check_expert(expert, plant, True)  # a feed-forward graph converts to torch
    s = torch.randn(9, plant.state_dim)
    torch.testing.assert_close(expert(s), net(s).detach(), atol=1e-5, rtol=0)


def test_polynomial_expert_threed_formula():
    cfg, plant = plant_of("threed")
    expert = build_expert("p", cfg.expert.polynomial_threed, plant)
    check_expert(expert, plant, True)
    s = torch.tensor([[0.1, -0.2, 0.3], [-0.4, 0.25, -0.1]])
    x, y, z = s.T.double()
    expected = 10 * (0.634 * x - 0.296 * y - 0.153 * z + 0.053 * x**2 - 1.215 * x**3)
    torch.testing.assert_close(expert(s)[:, 0].double(), expected, atol=1e-6, rtol=0)


@pytest.mark.parametrize("system", SYSTEMS)
def test_polynomial_expert_on_each_plant(system):
    _, plant = plant_of(system)
    n = plant.state_dim
    if plant.control_dim > 1:  # it gives one control: refused before anything runs, by name
        with pytest.raises(ConfigError, match=rf"expert\.polynomial_threed: a polynomial expert gives one control; "
                                              rf"{system} takes 2"):
            validate(make_cfg(f"system={system}", "expert=[polynomial_threed]"))
        return
    expert = PolynomialController([1.0, -2.0], [[1] + [0] * (n - 1), [0] * (n - 1) + [2]], scale=0.5)
    check_expert(expert, plant, True)


def test_polynomial_with_wrong_dimension_is_refused():
    with pytest.raises(ConfigError, match=r"expert\.polynomial_threed\.powers"):
        validate(make_cfg("system=oscillator", "expert=[polynomial_threed]"))


def test_lqr_gain_known_scalar_case():
    # a = b = q = r = 1: the DARE is P^2 = P + 1, so P is the golden ratio and K = P / (1 + P).
    K = lqr_gain(np.eye(1), np.eye(1), np.eye(1), np.eye(1))
    golden = (1 + 5**0.5) / 2
    assert abs(K[0, 0] - golden / (1 + golden)) < 1e-9


@pytest.mark.parametrize("system", SYSTEMS)
def test_lqr_expert_stabilises_the_linearisation(system):
    cfg, plant = plant_of(system)
    expert = build_expert("lqr", make_cfg(f"system={system}", "expert=[lqr]").expert.lqr, plant)
    check_expert(expert, plant, True)
    A, B = plant.linearize()
    closed = A.double() - B.double() @ expert.gain.double()
    assert torch.linalg.eigvals(closed).abs().max() < 1.0


def test_missing_and_corrupt_checkpoints_name_the_file(tmp_path):
    cfg, plant = plant_of("oscillator")
    missing = tmp_path / "nowhere.pt"
    with pytest.raises(ArtefactError, match="nowhere.pt"):
        MLPController.load(missing)
    _, good = random_mlp(plant, tmp_path)
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(good.read_bytes()[:100])
    with pytest.raises(ArtefactError, match="corrupt.pt"):
        MLPController.load(corrupt)
    bad_onnx = tmp_path / "bad.onnx"
    bad_onnx.write_bytes(b"not an onnx file")
    with pytest.raises(ArtefactError, match="bad.onnx"):
        onnx_expert(bad_onnx)


def test_wrong_output_shape_is_refused(tmp_path):
    cfg, plant = plant_of("oscillator")
    net = MLPController(MLPSpec(2, 3, [4]))
    path = net.save(tmp_path / "three_outputs.pt")
    ecfg = make_cfg("expert=[ddpg_a]", f"expert.ddpg_a.path={path}").expert.ddpg_a
    with pytest.raises(ArtefactError, match="ddpg_a"):
        build_expert("ddpg_a", ecfg, plant)


def test_a_controller_of_the_wrong_input_size_is_refused_with_both_sizes(tmp_path):
    _, plant = plant_of("threed")
    path = MLPController(MLPSpec(4, 1, [4])).save(tmp_path / "four_inputs.pt")
    ecfg = make_cfg("system=threed", "expert=[ddpg_a]", f"expert.ddpg_a.path={path}").expert.ddpg_a
    with pytest.raises(ArtefactError, match="expects 4 inputs, but plant threed has 3 states"):
        build_expert("ddpg_a", ecfg, plant)


def test_a_zoo_expert_the_system_does_not_ship_names_what_it_has():
    _, plant = plant_of("threed")
    ecfg = make_cfg("system=threed", "expert=[ddpg_b]").expert.ddpg_b  # threed ships no ddpg_b
    with pytest.raises(ArtefactError, match=r"system threed has no zoo expert 'ddpg_b'.*\['ddpg_a', 'paper_a', 'paper_b'\]"):
        build_expert("ddpg_b", ecfg, plant)


def test_tiny_ddpg_run_improves_the_return():
    overrides = ["system=oscillator", "expert=[ddpg_b]", "eval.num_initial_states=200",
                 "expert.ddpg_b.train.init_random_frames=2048", "expert.ddpg_b.train.frames_per_batch=512"]
    cfg0 = make_cfg(*overrides, "expert.ddpg_b.train.total_frames=2048")
    untrained, _ = train_ddpg("ddpg_b", ddpg_plant(cfg0, "ddpg_b"), cfg0.expert.ddpg_b.train, progress=False)
    cfg = make_cfg(*overrides, "expert.ddpg_b.train.total_frames=12288")
    trained, stats = train_ddpg("ddpg_b", ddpg_plant(cfg, "ddpg_b"), cfg.expert.ddpg_b.train, progress=False)
    before, after = eval_scorer(cfg)(untrained), eval_scorer(cfg)(trained)
    assert stats["frames"] >= 12288
    assert after["return"] > before["return"] + 10, (before, after)


ZOO_ENTRIES = sorted((card.parent.name, card.stem) for card in ZOO.glob("*/*.json"))


@pytest.mark.parametrize("system, name", ZOO_ENTRIES)
def test_zoo_cards_are_reproduced_by_the_evaluation_code(system, name):
    card = json.loads((ZOO / system / f"{name}.json").read_text())
    assert card["system"] == system and card["name"] == name and card["seed"] == card["train"]["seed"]
    evaluated_on = card["evaluation"]  # the states the card was measured on
    cfg = make_cfg(f"system={system}", f"expert=[{name}]", f"eval.seed={evaluated_on['seed']}",
                   f"eval.num_initial_states={evaluated_on['num_initial_states']}")
    _, plant = plant_of(system)
    expert = build_expert(name, cfg.expert[name], plant)
    metrics = eval_scorer(cfg)(expert)
    # float32 closed loops round differently on another CPU (the cards were made on an Intel Xeon; on an AMD EPYC,
    # one of 500 threed states and up to 0.4 % of the energy moved), and a long horizon amplifies it: one state, 1 %
    one_state = 1 / evaluated_on["num_initial_states"]
    assert metrics["safe_rate"] == pytest.approx(card["evaluation"]["safe_rate"], abs=one_state + 1e-6)
    assert metrics["energy"] == pytest.approx(card["evaluation"]["energy"], rel=1e-2)
    assert controller_spectral_product(expert) == pytest.approx(card["evaluation"]["lipschitz"], rel=1e-6)


@pytest.mark.slow  # an end-to-end run: `pytest -m 'not slow'` leaves it out
def test_experts_stage_trains_into_the_run_dir_and_resumes(tmp_path):
    from cocktail.experts import build_experts
    from cocktail.schedule import run

    overrides = ["system=oscillator", "stage=experts", "expert=[ddpg_b,lqr]", "budget=smoke", "eval.num_initial_states=20",
                 "expert.ddpg_b.train.total_frames=2048", "expert.ddpg_b.train.init_random_frames=1024",
                 "expert.ddpg_b.train.frames_per_batch=512", "expert.ddpg_b.train.updates_per_batch=4",
                 "verifier=none", "parallel=false"]  # the run that resumes needs neither
    out = run(make_cfg(*overrides), tmp_path)["experts"]
    assert set(out) == {"ddpg_b"} and (tmp_path / "experts" / "ddpg_b.pt").is_file()
    cfg = make_cfg(*overrides)
    experts = build_experts(cfg.expert, make_plant(cfg.system), tmp_path)  # the run dir's expert wins over the zoo
    zoo = build_experts(cfg.expert, make_plant(cfg.system))
    s = torch.rand(5, 2)
    assert not torch.equal(experts["ddpg_b"](s), zoo["ddpg_b"](s))
    # inside stage=all, a finished expert is reused rather than retrained
    resumed = run(make_cfg(*[o for o in overrides if o != "stage=experts"], "stage=all", "experts.retrain=true"),
                  tmp_path)
    assert resumed["experts"]["ddpg_b"] == out["ddpg_b"]


def test_ddpg_resumes_from_its_last_checkpoint(tmp_path):
    base = ["system=oscillator", "expert=[ddpg_b]", "expert.ddpg_b.train.init_random_frames=1024",
            "expert.ddpg_b.train.frames_per_batch=512", "expert.ddpg_b.train.updates_per_batch=4",
            "expert.ddpg_b.train.checkpoint_every=2"]
    short = make_cfg(*base, "expert.ddpg_b.train.total_frames=4096")  # then "killed"
    _, first = train_ddpg("ddpg_b", ddpg_plant(short, "ddpg_b"), short.expert.ddpg_b.train, progress=False,
                          checkpoint=tmp_path)
    assert first["resumed_from_frame"] == 0 and (tmp_path / "state.pt").is_file()
    assert (tmp_path / "buffer.pt").is_file()
    longer = make_cfg(*base, "expert.ddpg_b.train.total_frames=8192")
    _, second = train_ddpg("ddpg_b", ddpg_plant(longer, "ddpg_b"), longer.expert.ddpg_b.train, progress=False,
                           checkpoint=tmp_path)
    assert second["resumed_from_frame"] == 4096 and second["frames"] == 8192


def test_lqr_on_a_plant_with_a_non_finite_jacobian_names_the_entries():
    cfg = make_cfg("system=oscillator", "system.dynamics=conftest.singular_oscillator", "expert=[lqr]")
    plant = make_plant(cfg.system)
    with pytest.raises(ArtefactError, match=r"expert lqr: the Jacobian A of oscillator .* non-finite entries at \[\["):
        build_expert("lqr", cfg.expert.lqr, plant)


TINY_DDPG = ["expert.{0}.train.total_frames=3072", "expert.{0}.train.init_random_frames=1024",
             "expert.{0}.train.frames_per_batch=256", "expert.{0}.train.updates_per_batch=2"]


def test_ddpg_keeps_the_snapshot_with_the_lowest_score():
    cfg = make_cfg("system=oscillator", "expert=[paper_b]", "expert.paper_b.train.snapshot.every=1",
                   *[o.format("paper_b") for o in TINY_DDPG])
    probe, seen = torch.rand(4, 2), []

    def score(actor):  # the third snapshot scores best
        seen.append(actor(probe).detach().clone())
        return {"score": [0.0, abs(len(seen) - 3)], "safe_rate": 0.5, "shared_failures": 0.0}

    actor, stats = train_ddpg("paper_b", ddpg_plant(cfg, "paper_b"), cfg.expert.paper_b.train, progress=False,
                              score=score)
    assert len(seen) == len(stats["scored_snapshots"]) >= 5
    assert torch.equal(actor(probe), seen[2]) and not torch.equal(seen[2], seen[-1])
    assert stats["snapshot"]["frames"] == stats["scored_snapshots"][2]["frames"]


def test_snapshot_score_counts_the_failures_shared_with_the_partner():
    from cocktail.experts.ddpg import snapshot_score

    cfg = make_cfg("system=oscillator", "expert=[paper_a,paper_b]", "eval.num_initial_states=200")
    _, plant = plant_of("oscillator")
    a = build_expert("paper_a", cfg.expert.paper_a, plant)
    b = build_expert("paper_b", cfg.expert.paper_b, plant)
    scorer = eval_scorer(cfg)
    snapshot = cfg.expert.paper_b.train.snapshot
    itself = snapshot_score(snapshot, scorer, a)(a)
    assert itself["shared_failures"] == pytest.approx(1 - itself["safe_rate"])
    other = snapshot_score(snapshot, scorer, a)(b)
    unsafe_a, unsafe_b = (~scorer.per_trajectory(e)["safe"] for e in (a, b))
    assert other["shared_failures"] == pytest.approx((unsafe_a & unsafe_b).float().mean().item())
    distance = abs(other["safe_rate"] - snapshot.safe_rate)
    assert other["score"] == pytest.approx([max(0, distance - snapshot.tolerance), other["shared_failures"], distance])
    assert snapshot_score(snapshot, scorer)(b)["shared_failures"] == 0.0


def test_paper_b_is_trained_against_the_zoo_paper_a_and_a_missing_complement_is_named(tmp_path):
    from cocktail.schedule import run

    overrides = ["system=oscillator", "stage=experts", "expert=[paper_b]", "budget=smoke",
                 *[o.format("paper_b") for o in TINY_DDPG]]
    card = run(make_cfg(*overrides), tmp_path / "ok")["experts"]["paper_b"]
    assert 0.0 <= card["safe_rate"] <= 1.0
    trained = json.loads((tmp_path / "ok" / "experts" / "paper_b.json").read_text())["training"]
    assert trained["snapshot"]["frames"] in [s["frames"] for s in trained["scored_snapshots"]]
    with pytest.raises(ArtefactError, match="expert 'nope' .*complement.* oscillator"):
        run(make_cfg(*overrides, "expert.paper_b.train.snapshot.complement=nope"), tmp_path / "bad")


def test_the_smoke_budget_caps_ddpg_training(tmp_path):
    from cocktail.schedule import run

    cfg = make_cfg("system=oscillator", "stage=experts", "expert=[paper_a]", "budget=smoke",
                   "expert.paper_a.train.updates_per_batch=2")
    assert cfg.experts.max_frames == 4096 and cfg.expert.paper_a.train.total_frames > 4096
    run(cfg, tmp_path)
    card = json.loads((tmp_path / "experts" / "paper_a.json").read_text())
    assert card["training"]["frames"] == 4096 and card["train"]["total_frames"] == 4096


def test_a_wrong_expert_file_stops_the_run_before_any_stage(tmp_path):
    from cocktail.schedule import run

    net = MLPController(MLPSpec(3, 1, [4]))  # three inputs: the oscillator has two states
    path = export_onnx(net, 3, tmp_path / "three.onnx")
    cfg = make_cfg("system=oscillator", "expert=[ddpg_a,onnx]", f"expert.onnx.path={path}", "budget=smoke")
    with pytest.raises(ArtefactError, match="expects 3 inputs"):
        run(cfg, tmp_path / "run")
    assert not (tmp_path / "run").exists()  # nothing ran, nothing was written
    with pytest.raises(ArtefactError, match="ONNX file not found"):
        run(make_cfg("system=oscillator", "expert=[ddpg_a,onnx]", f"expert.onnx.path={tmp_path / 'nope.onnx'}",
                     "stage=mix"), tmp_path / "run")


def test_the_lqr_holds_the_origin_where_u_0_does_not():
    """TORA's specification writes x4' = u - 10: its LQR is trimmed to u = 10 at the origin (a fixed point of the
    step), and it keeps the specification's initial states in X; on the other plants the trim is 0."""
    from cocktail.experts import lqr_controller

    tora = ControlSystem(make_cfg("system=tora").system, batch_size=1)
    lqr = lqr_controller(tora, [], [])
    torch.testing.assert_close(lqr(torch.zeros(1, 4)), torch.tensor([[10.0]]))
    assert tora.next_state(torch.zeros(1, 4), lqr(torch.zeros(1, 4))).abs().max() < 1e-5
    s = tora.init_low + (tora.init_high - tora.init_low) * torch.rand(256, 4, generator=torch.Generator().manual_seed(0))
    for _ in range(tora.horizon):
        s = tora.next_state(s, tora.clip_control(lqr(s)))
        assert tora.in_safe_set(s).all()
    oscillator = ControlSystem(make_cfg("system=oscillator").system, batch_size=1)
    assert torch.equal(lqr_controller(oscillator, [], []).trim, torch.zeros(1))
