import pytest
import torch
from conftest import eval_scorer, make_cfg
from tensordict import TensorDict
from torch import nn
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import ExplorationType, check_env_specs, set_exploration_type

from cocktail.experts import LinearController, PolynomialController
from cocktail.mixing import MixedController, MixingTransform
from cocktail.ppo import make_actor, make_weights_net, train_policy
from cocktail.systems import ControlSystem, make_plant


def oscillator_experts():
    """A decent linear feedback and a destabilising one, so that the weights matter."""
    good = LinearController(torch.tensor([[2.0, 3.0]]))
    bad = PolynomialController([6.0], [[1, 0]])
    return nn.ModuleDict({"good": good, "bad": bad})


def mixed_env(mode, batch=4, bound=2.0):
    cfg = make_cfg("system=oscillator", "system.disturbance=[0.0,0.0]")
    plant = ControlSystem(cfg.system, batch_size=batch, reward=cfg.reward, seed=0)
    return TransformedEnv(plant, MixingTransform(oscillator_experts(), plant.u_low, plant.u_high, mode, bound))


@pytest.mark.parametrize("mode", ["weights", "switch"])
def test_transformed_env_specs(mode):
    env = mixed_env(mode)
    check_env_specs(env)
    assert env.action_spec.shape == (4, 2)


def test_u_is_the_clipped_weighted_sum():
    env = mixed_env("weights", batch=3)
    s = torch.tensor([[0.5, -0.2], [1.9, 0.5], [-0.3, 0.1]])
    td = env.reset(TensorDict({"state": s}, batch_size=[3]), set_state=True)
    k_good = -(2.0 * s[:, 0] + 3.0 * s[:, 1])  # -0.4, -5.3, 0.3
    k_bad = 6.0 * s[:, 0]  # 3.0, 11.4, -1.8
    torch.testing.assert_close(td["expert_u"][..., 0], torch.stack([k_good, k_bad], -1))
    a = torch.tensor([[1.0, 0.5], [-2.0, 2.0], [-2.0, 0.0]])  # rows 2 and 3: weights at the bound A_B = 2
    nxt = env.step(td.set("action", a))["next"]
    torch.testing.assert_close(nxt["u"][:, 0], torch.tensor([1.1, 20.0, -0.6]))  # row 2: 33.4 clipped to U
    assert torch.equal(td["action"], a), "the rollout keeps the weights as the action"


def test_policy_samples_stay_within_the_weight_bound():
    env = mixed_env("weights", batch=256, bound=2.0)
    cfg = make_cfg("mix.init_std=3.0")
    actor = make_actor(make_weights_net(2, 2, "weights", cfg.mix), env, "weights", cfg.mix)
    with set_exploration_type(ExplorationType.RANDOM):
        a = actor(env.reset())["action"]
    assert a.abs().max() <= 2.0 and a.abs().max() > 1.5


def test_switching_applies_exactly_one_expert():
    env = mixed_env("switch", batch=64)
    cfg = make_cfg()
    actor = make_actor(make_weights_net(2, 2, "switch", cfg.switch), env, "switch", cfg.switch)
    with set_exploration_type(ExplorationType.RANDOM):
        traj = env.rollout(20, actor, break_when_any_done=False)
    applied = traj["next", "u"]
    candidates = traj["expert_u"].clamp(-20, 20)  # [B, T, experts, 1]
    matches = (candidates == applied.unsqueeze(-2)).all(-1)
    assert matches.any(-1).all()
    assert (traj["action"].sum(-1) == 1).all()
    # the deterministic A_S controller too
    controller = MixedController(make_weights_net(2, 2, "switch", cfg.switch), oscillator_experts(), "switch", 2.0,
                                 [-20.0], [20.0])
    s = torch.rand(100, 2) * 4 - 2
    u = controller(s)
    options = torch.stack([e(s) for e in oscillator_experts().values()], -2).clamp(-20, 20)
    assert (options == u.unsqueeze(-2)).all(-1).any(-1).all()


def test_short_ppo_run_increases_the_return(tmp_path):
    cfg = make_cfg("system=oscillator", "eval.num_initial_states=200", "mix.total_frames=32000",
                   "mix.frames_per_batch=1600", "mix.minibatch_size=400", "mix.num_envs=32", "mix.eval_every=5")
    experts = oscillator_experts()
    untrained = MixedController(make_weights_net(2, 2, "weights", cfg.mix), experts, "weights", 2.0, [-20.0], [20.0])
    score = eval_scorer(cfg)
    before = score(untrained)
    plant = make_plant(cfg.system, cfg.reward, cfg.mix.num_envs)
    trained, stats = train_policy(plant, experts, "weights", cfg.mix, tmp_path, score, progress=False)
    after = score(trained)
    assert after["return"] > before["return"] + 5, (before, after)
    assert (tmp_path / "best.pt").is_file()


def test_ppo_resumes_from_its_last_checkpoint(tmp_path):
    base = ["system=oscillator", "eval.num_initial_states=50", "mix.frames_per_batch=1600", "mix.minibatch_size=400",
            "mix.num_envs=32", "mix.eval_every=2", "mix.epochs=1"]
    experts = oscillator_experts()
    short = make_cfg(*base, "mix.total_frames=6400")  # 4 iterations, then "killed"
    plant = lambda: make_plant(short.system, short.reward, short.mix.num_envs)  # noqa: E731
    _, first = train_policy(plant(), experts, "weights", short.mix, tmp_path, eval_scorer(short), progress=False)
    assert first["resumed_from_iteration"] == 0 and (tmp_path / "checkpoint.pt").is_file()
    longer = make_cfg(*base, "mix.total_frames=12800")  # the same run, restarted with its full budget
    _, second = train_policy(plant(), experts, "weights", longer.mix, tmp_path, eval_scorer(longer), progress=False)
    assert second["resumed_from_iteration"] == 4
    assert [h["frames"] for h in second["history"]] == [0, 3200, 6400, 9600, 12800]


def test_less_energy_at_equal_safety_means_a_higher_return():
    """The reward's energy term and the reported energy agree: same safe trajectories, less sum |u|, more return."""
    from cocktail.metrics import Scorer

    cfg = make_cfg("system=oscillator", "system.disturbance=[0.0,0.0]")
    states = torch.rand(200, 2, generator=torch.Generator().manual_seed(0)) * 1.0 - 0.5
    gentle = LinearController(torch.tensor([[1.0, 2.0]]))
    forceful = LinearController(torch.tensor([[4.0, 6.0]]))
    score = Scorer(cfg.system, cfg.reward, states)
    a, b = score(gentle), score(forceful)
    assert a["safe_rate"] == b["safe_rate"] == 1.0
    assert abs(a["energy"] - b["energy"]) > 1.0
    assert (a["energy"] < b["energy"]) == (a["return"] > b["return"])
    # the gap in return is exactly the energy gap in units of the control bound, times the control weight
    gap = cfg.reward.control_weight * (b["energy"] - a["energy"]) / 20.0
    assert a["return"] - b["return"] == pytest.approx(gap, rel=1e-4)


def test_a_w_is_never_below_its_special_cases_on_validation(tmp_path):
    """Warm-started at the best single expert and selected among the PPO iterates and the special cases."""
    import json

    from cocktail.metrics import equally_safe
    from cocktail.schedule import run

    overrides = ["system=oscillator", "expert=[ddpg_a,lqr]", "budget=smoke", "verifier=none"]
    run(make_cfg(*overrides, "stage=switch"), tmp_path)
    run(make_cfg(*overrides, "stage=mix"), tmp_path)
    card = json.loads((tmp_path / "mix" / "card.json").read_text())
    assert set(card["candidates"]) == {"expert:ddpg_a", "expert:lqr", "A_S", "ppo"}
    chosen = card["candidates"][card["selected"]]
    same = equally_safe(card["candidates"])
    assert card["selected"] in same  # not shown less safe than the safest (the paired sign test)
    for name in same:  # and the least energy of those
        assert chosen["energy"] <= card["candidates"][name]["energy"], name
    # the saved A_W is the selected policy: re-scored on validation it reproduces the card
    from cocktail.experts import build_experts
    from cocktail.metrics import Scorer
    from cocktail.ppo import load_policy
    from cocktail.systems import validation_states

    cfg = make_cfg(*overrides)
    plant = make_plant(cfg.system, cfg.reward)
    a_w = load_policy(tmp_path / "mix" / "best.pt", build_experts(cfg.expert, plant), plant)
    scorer = Scorer(cfg.system, cfg.reward, validation_states(plant, cfg.eval), seed=cfg.seed)
    again = scorer(a_w)
    assert again["safe_rate"] == chosen["safe_rate"] and again["energy"] == pytest.approx(chosen["energy"], rel=1e-5)
    # A_W∇ starts from a weights mixture (never A_S's argmax), is kept by the one rule, and teaches if it is chosen
    from cocktail.metrics import choose

    grad = card["gradient"]
    assert grad["start"] in card["candidates"] and grad["start"] != "A_S"
    assert {"iteration": 0 if grad["selected"] == "start" else int(grad["selected"].split()[-1]),
            **grad["best"]} in grad["history"]
    again = scorer(load_policy(tmp_path / "mix" / "gradient.pt", build_experts(cfg.expert, plant), plant))
    from cocktail.io import load_torch
    from cocktail.ppo import GRADIENT_POLICY_KIND

    saved = load_torch(tmp_path / "mix" / "gradient.pt")  # its own kind, with the settings that trained it
    assert saved["kind"] == GRADIENT_POLICY_KIND and saved["gradient"]["iterations"] == cfg.mix_gradient.iterations
    assert again["safe_rate"] == grad["best"]["safe_rate"]
    assert again["energy"] == pytest.approx(grad["best"]["energy"], rel=1e-5)
    assert card["teacher"] == choose({"A_W": chosen, "A_W_grad": grad["best"]})


class Interrupt(Exception):
    pass


class RecordingLogger:
    def __init__(self):
        self.logged = []

    def log_scalar(self, name, value, step):
        self.logged.append((name, step))


def test_a_resumed_ppo_run_logs_every_step_once(tmp_path):
    cfg = make_cfg("system=oscillator", "eval.num_initial_states=50", "mix.frames_per_batch=1600",
                   "mix.minibatch_size=800", "mix.num_envs=32", "mix.eval_every=2", "mix.epochs=1",
                   "mix.total_frames=9600")
    experts, scorer, logger = oscillator_experts(), eval_scorer(cfg), RecordingLogger()
    calls = []

    def killed_at_the_third_validation(controller):  # after iteration 4's logging, before its checkpoint
        calls.append(1)
        if len(calls) == 3:
            raise Interrupt
        return scorer(controller)

    plant = lambda: make_plant(cfg.system, cfg.reward, cfg.mix.num_envs)  # noqa: E731
    with pytest.raises(Interrupt):
        train_policy(plant(), experts, "weights", cfg.mix, tmp_path, killed_at_the_third_validation, logger=logger,
                     progress=False)
    _, stats = train_policy(plant(), experts, "weights", cfg.mix, tmp_path, scorer, logger=logger, progress=False)
    assert stats["resumed_from_iteration"] == 2
    assert len(logger.logged) == len(set(logger.logged))  # no step logged twice
    steps = sorted({step for name, step in logger.logged if name == "mix/reward"})
    assert steps == [1600 * i for i in range(1, 7)]
