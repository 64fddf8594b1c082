"""Refinement without gradients (cocktail/evolve.py): the batched population cost and CMA-ES's selection."""

import pytest
import torch
from conftest import make_cfg
from omegaconf import OmegaConf
from torch.nn.utils import parameters_to_vector

from cocktail.attacks import Attack, AttackedController, attack_without_plant_gradient, input_gradient
from cocktail.config import ConfigError, GradientFreeConfig
from cocktail.evolve import population_cost, train_without_gradients, with_weights
from cocktail.metrics import Scorer, choose
from cocktail.nets import MLPController, MLPSpec
from cocktail.systems import ControlSystem
from cocktail.validate import validate


def oscillator():
    cfg = make_cfg("system=oscillator")
    plant = ControlSystem(cfg.system, batch_size=1)
    states = plant.init_low + (plant.init_high - plant.init_low) * torch.rand(
        200, 2, generator=torch.Generator().manual_seed(5))
    return plant, Scorer(cfg.system, cfg.reward, states, seed=3, same_safety_level=0.05)


def three_candidates(plant):
    """A small network's weights and two perturbations of them, 16 states of X0 and their disturbances."""
    torch.manual_seed(0)
    base = MLPController(MLPSpec(2, 1, [8]))
    x0 = parameters_to_vector(base.parameters()).detach()
    candidates = torch.stack([x0, x0 + 0.3 * torch.randn_like(x0), x0 - 0.3 * torch.randn_like(x0)])
    g = torch.Generator().manual_seed(1)
    s0 = plant.init_low + (plant.init_high - plant.init_low) * torch.rand(16, 2, generator=g)
    noise = (2 * torch.rand(plant.horizon, 16, 2, generator=g) - 1) * plant.disturbance
    return base, candidates, s0, noise


def cost_by_hand(controller, plant, s0, noise, energy_weight: float) -> torch.Tensor:
    """population_cost's cost of one controller, rolled out step by step."""
    s, B = s0.clone(), len(s0)
    alive, inside, energy = torch.ones(B, dtype=torch.bool), torch.zeros(B), torch.zeros(B)
    with torch.no_grad():  # an attack's input gradient is taken under its own enable_grad
        for t in range(plant.horizon):
            u = plant.clip_control(controller(s))
            energy += alive * u.abs().sum(-1)
            s = torch.where(alive[:, None], plant.next_state(s, u, noise[t]), s)
            alive &= plant.in_safe_set(s)[:, 0]
            inside += alive
    return (1 - inside / plant.horizon + energy_weight * energy / (plant.horizon * plant.u_scale)).mean()


def test_each_candidate_s_cost_is_its_own_rollout():
    """Three candidates stepped in one batch cost what each costs rolled out alone, step by step by hand."""
    plant, _ = oscillator()
    base, candidates, s0, noise = three_candidates(plant)
    batched = population_cost(base, candidates, plant, s0, noise, 0.01)
    for k, flat in enumerate(candidates):
        alone = cost_by_hand(with_weights(base, flat), plant, s0, noise, 0.01)
        torch.testing.assert_close(batched[k], alone, rtol=1e-5, atol=1e-6)
    assert batched.std() > 0  # the candidates really differ


class SignOfOutput(Attack):
    """A deterministic attack that needs each controller's own input gradient: delta = box * sign(d sum u / d obs)."""

    def perturb(self, controller, state):
        return self.row_box(state) * input_gradient(lambda x: controller(x).sum(-1), state, (), True).sign()


def test_under_attack_each_candidate_reads_its_own_gradient_and_the_clean_cost_is_kept():
    """The attacked block of each candidate costs what that candidate alone costs under the attack (its own
    gradient, the same states and disturbances); weight 0 gives the clean cost, a budget of 0 (1 + weight) x it."""
    plant, _ = oscillator()
    base, candidates, s0, noise = three_candidates(plant)
    clean = population_cost(base, candidates, plant, s0, noise, 0.01)
    attack = SignOfOutput(plant.attack_box(0.3))
    attacked = population_cost(base, candidates, plant, s0, noise, 0.01, attack, attack_weight=1.0) - clean
    for k, flat in enumerate(candidates):
        alone = population_cost(base, flat[None], plant, s0, noise, 0.01, attack, attack_weight=1.0)[0] - clean[k]
        torch.testing.assert_close(attacked[k], alone, rtol=1e-5, atol=1e-6)
        by_hand = cost_by_hand(AttackedController(with_weights(base, flat), attack), plant, s0, noise, 0.01)
        torch.testing.assert_close(attacked[k], by_hand, rtol=1e-5, atol=1e-6)
    assert (attacked > clean).any()  # the attack costs something here
    torch.testing.assert_close(population_cost(base, candidates, plant, s0, noise, 0.01, attack, 0.0), clean)
    nothing = SignOfOutput(plant.attack_box(0.0))
    torch.testing.assert_close(population_cost(base, candidates, plant, s0, noise, 0.01, nothing, 0.5), 1.5 * clean)


def test_the_costs_attack_is_one_the_run_has_and_needs_no_plant_gradient():
    """refine.gradient_free.attack names an attack of the run that a black box can run, or is refused naming the
    key; on a torch plant it is asked only where refine takes that path, so a run without it need not have it."""
    cfg = make_cfg("system=oscillator")
    key = "refine.gradient_free.attack"
    assert attack_without_plant_gradient(cfg, None, key) is None
    assert attack_without_plant_gradient(cfg, "pgd", key).kind == "pgd"
    with pytest.raises(ConfigError, match=key + ": fgsmm is not an attack of this run"):
        attack_without_plant_gradient(cfg, "fgsmm", key)
    with pytest.raises(ConfigError, match=key + ": safety needs gradients through the plant"):
        attack_without_plant_gradient(cfg, "safety", key)
    validate(make_cfg("system=oscillator", "attack=[fgsm]"))  # pgd by default, but never asked there
    with pytest.raises(ConfigError, match=key + ": pgd is not an attack of this run"):
        validate(make_cfg("system=inverted_pendulum", "attack=[fgsm]"))
    validate(make_cfg("system=inverted_pendulum", "attack=[fgsm]", f"{key}=fgsm"))


def test_cma_es_improves_a_weak_start_and_never_returns_a_worse_one():
    """From a random network (S_r 11.5 % on these validation states) ten generations find one far safer; with a
    step size that only destroys, the start is what comes back."""
    plant, select = oscillator()
    torch.manual_seed(0)
    start = MLPController(MLPSpec(2, 1, [8]))
    before = select(start)["safe_rate"]
    es = OmegaConf.structured(GradientFreeConfig(generations=10, population=8, states=32, eval_every=2, sigma=0.5))
    refined, card = train_without_gradients(start, plant, es, select)
    assert before < 0.2 and select(refined)["safe_rate"] > before + 0.5
    assert card["selected"] != "start" and [h["generation"] for h in card["history"]] == [0, 2, 4, 6, 8, 10]
    good = refined
    wild = OmegaConf.structured(GradientFreeConfig(generations=2, population=4, states=16, eval_every=1, sigma=50.0))
    kept, card = train_without_gradients(good, plant, wild, select)
    assert card["selected"] == "start" and max(h["safe_rate"] for h in card["history"][1:]) < select(good)["safe_rate"]
    torch.testing.assert_close(parameters_to_vector(kept.parameters()), parameters_to_vector(good.parameters()))


def test_a_mean_the_robustness_check_refuses_is_never_chosen():
    """refine's guard (the refined kappa* not less safe than kappa_D under attack) is asked of the chosen mean; a
    refused one leaves the selection, which chooses again, up to guard_tries means, then the start comes back. A
    guard that passes everything changes nothing."""
    plant, select = oscillator()
    torch.manual_seed(0)
    start = MLPController(MLPSpec(2, 1, [8]))
    es = OmegaConf.structured(GradientFreeConfig(generations=4, population=8, states=32, eval_every=2, sigma=0.5))
    plain, card_plain = train_without_gradients(start, plant, es, select)
    assert card_plain["selected"] != "start" and card_plain["refused_less_robust"] == []
    offered = {("start" if h["generation"] == 0 else f"generation {h['generation']}"):
               {k: v for k, v in h.items() if k != "generation"} for h in card_plain["history"]}
    second = choose({k: m for k, m in offered.items() if k != card_plain["selected"]})
    assert second != "start"  # two means to ask here
    asked = []

    def refuse(controller) -> bool:
        asked.append(parameters_to_vector(controller.parameters()))
        return False

    once = OmegaConf.merge(es, {"guard_tries": 1})
    kept, card = train_without_gradients(start, plant, once, select, robust=refuse)
    assert card["selected"] == "start" and card["refused_less_robust"] == [card_plain["selected"]]
    torch.testing.assert_close(asked, [parameters_to_vector(plain.parameters())])  # once, the chosen mean
    torch.testing.assert_close(parameters_to_vector(kept.parameters()), parameters_to_vector(start.parameters()))
    assert card["best"] == select(start) and card["history"] == card_plain["history"]
    asked.clear()
    kept, card = train_without_gradients(start, plant, es, select, robust=refuse)  # guard_tries 3: both means
    assert card["selected"] == "start" and card["refused_less_robust"] == [card_plain["selected"], second]
    assert len(asked) == 2
    first_only = lambda c: not torch.equal(parameters_to_vector(c.parameters()), asked[0])  # noqa: E731
    kept, card = train_without_gradients(start, plant, es, select, robust=first_only)
    assert card["selected"] == second and card["refused_less_robust"] == [card_plain["selected"]]
    torch.testing.assert_close(parameters_to_vector(kept.parameters()), asked[1])
    assert card["best"] == offered[second]
    passed, card_passed = train_without_gradients(start, plant, es, select, robust=lambda c: True)
    assert card_passed["selected"] == card_plain["selected"] and card_passed["refused_less_robust"] == []
    torch.testing.assert_close(parameters_to_vector(passed.parameters()), parameters_to_vector(plain.parameters()))


def test_refine_holds_kappa_star_to_the_worst_cases_the_distillation_kept(tmp_path):
    """refine reads kappa_D's worst cases (with their safe states) from the distillation's card, or, for a run dir
    distilled before the card kept them, finds none there and computes them itself."""
    from types import SimpleNamespace

    from cocktail.io import save_json
    from cocktail.layout import RunDir
    from cocktail.refine import _kappa_d_worst

    ctx = SimpleNamespace(paths=RunDir(tmp_path))
    assert _kappa_d_worst(ctx) is None  # nothing distilled yet
    card = RunDir(tmp_path).student_card("kappa_star")
    save_json({"training": {"robustness": {}}}, card)
    assert _kappa_d_worst(ctx) is None  # an older card: rates only
    worst = {"0.1": {"safe_rate": 0.5, "safe_states": "4:c0", "same_safety_level": 0.05}}
    save_json({"training": {"kappa_D_worst": worst}}, card)
    assert _kappa_d_worst(ctx) == worst
