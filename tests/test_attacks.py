
import pytest
import torch
from conftest import make_cfg
from torch import nn

from cocktail.attacks import AttackedController, SafetyAttack, make_attack
from cocktail.experts import LinearController
from cocktail.systems import ControlSystem


class NonDifferentiable(nn.Module):
    """A controller attacks must treat as a black box (as they do an ONNX expert)."""

    differentiable = False

    def __init__(self, inner):
        super().__init__()
        self.inner = inner

    def forward(self, s):
        with torch.no_grad():
            return self.inner(s)


def setup(system="oscillator"):
    cfg = make_cfg(f"system={system}")
    plant = ControlSystem(cfg.system, batch_size=1, reward=cfg.reward)
    # a steep saturating controller: its output deviation varies strongly with the state
    n = plant.state_dim
    gain = torch.linspace(1.0, 3.0, n).unsqueeze(0) * 4
    controller = nn.Sequential(LinearController(gain), nn.Tanh(), LinearController(-torch.tensor([[15.0]])))
    g = torch.Generator().manual_seed(1)
    states = plant.init_low + (plant.init_high - plant.init_low) * torch.rand(400, n, generator=g)
    return cfg, plant, controller, states


@pytest.mark.parametrize("system", ["oscillator", "cartpole"])
@pytest.mark.parametrize("kind", ["noise", "fgsm", "pgd", "safety"])
@pytest.mark.parametrize("differentiable", [True, False])
def test_attack_stays_inside_its_budget(system, kind, differentiable):
    cfg, plant, controller, states = setup(system)
    if not differentiable:
        controller = NonDifferentiable(controller)
    attack = make_attack(cfg.attack[kind], 0.1, plant, seed=0)
    delta = attack.perturb(controller, states)
    box = 0.1 * plant.attack_scale
    assert (delta.abs() <= box + 1e-6).all()
    assert delta.abs().max() > 0
    if system == "cartpole":  # only x and theta are perturbed
        assert delta[:, [1, 3]].abs().max() == 0


def output_deviation(controller, states, delta):
    with torch.no_grad():
        return (controller(states + delta) - controller(states)).square().sum(-1).mean().item()


@pytest.mark.parametrize("kind", ["fgsm", "pgd"])
@pytest.mark.parametrize("differentiable", [True, False])
def test_output_attacks_beat_random_noise(kind, differentiable):
    cfg, plant, controller, states = setup()
    if not differentiable:
        controller = NonDifferentiable(controller)
    noise = make_attack(cfg.attack.noise, 0.1, plant).perturb(controller, states)
    adv = make_attack(cfg.attack[kind], 0.1, plant).perturb(controller, states)
    assert output_deviation(controller, states, adv) > 1.5 * output_deviation(controller, states, noise)


def test_safety_attack_pushes_toward_the_boundary_more_than_noise():
    cfg, plant, controller, states = setup()
    safety = make_attack(cfg.attack.safety, 0.1, plant)
    assert isinstance(safety, SafetyAttack)
    noise = make_attack(cfg.attack.noise, 0.1, plant)

    def lookahead(delta):
        with torch.no_grad():
            s = plant.next_state(states, plant.clip_control(controller(states + delta)))
            worst = safety.boundary_distance(s)
            for _ in range(safety.horizon - 1):
                s = plant.next_state(s, plant.clip_control(controller(s)))
                worst = torch.maximum(worst, safety.boundary_distance(s))
        return worst.mean().item()

    assert lookahead(safety.perturb(controller, states)) > lookahead(noise.perturb(controller, states))


def test_attacked_controller_reads_the_perturbed_state():
    cfg, plant, controller, states = setup()
    attack = make_attack(cfg.attack.noise, 0.15, plant, seed=3)
    expected = controller(states + make_attack(cfg.attack.noise, 0.15, plant, seed=3).perturb(controller, states))
    torch.testing.assert_close(AttackedController(controller, attack)(states), expected.detach())


@pytest.mark.parametrize("kind", ["fgsm", "pgd"])
def test_a_saturated_mixture_takes_the_attack_its_expert_takes(kind):
    """A_W's clip to U is inside the controller; an expert's is the plant's. The output attacks differentiate both
    before the clip, so a one-hot mixture of a saturating expert is perturbed exactly as the expert alone is (with
    the clip inside, its gradient is zero where it saturates and the attack does nothing)."""
    from cocktail.mixing import MixedController
    from cocktail.ppo import single_expert_policy

    cfg, plant, _, states = setup()
    expert = LinearController(torch.tensor([[200.0, 0.0]]))  # |u| > 20 = u_max wherever |s1| > 0.1
    experts = nn.ModuleDict({"hard": expert})
    mixture = MixedController(single_expert_policy(0, plant.obs_dim, 1, cfg.mix), experts, "weights", cfg.mix.bound,
                              plant.u_low, plant.u_high)
    assert (expert(states).abs() > plant.u_high).float().mean() > 0.9
    torch.testing.assert_close(mixture(states), plant.clip_control(expert(states)))
    alone = make_attack(cfg.attack[kind], 0.1, plant, seed=5).perturb(expert, states)
    mixed = make_attack(cfg.attack[kind], 0.1, plant, seed=5).perturb(mixture, states)
    torch.testing.assert_close(mixed, alone)
    assert mixed.abs().mean() > 0.5 * 0.1 * plant.attack_scale.mean()  # a real perturbation, not the random start


def test_max_attack_steps_caps_the_optimised_attacks_only():
    from cocktail.attacks import capped

    attacks = make_cfg("eval.max_attack_steps=1", "attack.pgd.steps=5", "attack.safety.steps=3").attack
    steps = {name: a.steps for name, a in capped(attacks, 1).items()}
    assert steps["pgd"] == steps["safety"] == 1 and list(steps) == list(attacks)
    assert {name: a.steps for name, a in capped(attacks, None).items()} == {n: a.steps for n, a in attacks.items()}
    assert attacks.pgd.steps == 5  # the run's config is left as it was
    _, plant, controller, states = setup()
    one = make_attack(capped(attacks, 1)["pgd"], 0.1, plant, seed=0).perturb(controller, states)
    assert torch.equal(one, make_attack(make_cfg("attack.pgd.steps=1").attack.pgd, 0.1, plant, seed=0).perturb(
        controller, states))


def test_unknown_attack_kind_is_refused():
    from cocktail.config import ConfigError
    from cocktail.validate import validate

    with pytest.raises(ConfigError, match=r"attack\.noise\.kind"):
        validate(make_cfg("attack.noise.kind=laser"))


@pytest.mark.parametrize("system", ["oscillator", "threed"])
def test_one_batched_evaluation_gives_the_numbers_of_one_simulation_per_setting(system):
    """evaluate_methods runs clean + every attack setting as one batch (one block of rows per setting, the same
    disturbance in every block): it must reproduce the per-setting simulations exactly."""
    from conftest import eval_scorer

    from cocktail.evaluate import attack_settings, evaluate_methods

    cfg = make_cfg(f"system={system}", "eval.num_initial_states=60", "system.horizon=30")
    _, plant, controller, _ = setup(system)
    methods = {"steep": controller, "black box": NonDifferentiable(controller)}
    scorer = eval_scorer(cfg)
    batched = evaluate_methods(methods, scorer, cfg.attack, seed=3, progress=False)["methods"]
    for name, c in methods.items():
        one_by_one = {"clean": scorer(c)} | {
            label: scorer(AttackedController(c, make_attack(a, eps, scorer.plant, seed=3)))
            for label, a, eps in attack_settings(cfg.attack)}
        for label, expected in one_by_one.items():
            got = batched[name][label]
            assert got["safe_rate"] == expected["safe_rate"], (name, label)
            assert got["energy"] == pytest.approx(expected["energy"], rel=1e-6, nan_ok=True), (name, label)
            assert got["safe_rate_ci95"] == expected["safe_rate_ci95"]
    # the settings really differ (the comparison is not between identical blocks)
    assert len({batched["steep"][label]["energy"] for label in batched["steep"] if label != "lipschitz"}) > 5
    from cocktail.evaluate import worst_over_attacks  # the distillation's robustness check: Table II's worst case

    worst = {f"{e:g}": min(batched["steep"][label]["safe_rate"] for label, _, eps in attack_settings(cfg.attack)
                           if eps == e) for e in (0.1, 0.15)}
    assert {eps: m["safe_rate"] for eps, m in worst_over_attacks(controller, scorer, cfg.attack, seed=3).items()} == worst


def test_block_budgets_perturb_each_block_as_a_separate_attack_would():
    cfg, plant, controller, states = setup()
    for kind in ("noise", "fgsm", "pgd", "safety"):
        both = make_attack(cfg.attack[kind], [0.1, 0.15], plant, seed=5).perturb(controller, states.repeat(2, 1))
        for j, eps in enumerate((0.1, 0.15)):
            alone = make_attack(cfg.attack[kind], eps, plant, seed=5).perturb(controller, states)
            torch.testing.assert_close(both[j * len(states):(j + 1) * len(states)], alone, rtol=0, atol=1e-6)
    with pytest.raises(ValueError, match="cannot be cut into 2 blocks"):
        make_attack(cfg.attack.noise, [0.1, 0.15], plant).perturb(controller, states[:3])
