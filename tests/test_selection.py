"""Model selection never sees the reported evaluation states: only the evaluate and report stages read them."""

import json

import pytest
from conftest import make_cfg

import cocktail.context
import cocktail.systems.plant
from cocktail.schedule import run
from cocktail.systems import evaluation_states, make_plant, validation_states

TRAINING_STAGES = ["plant", "mix", "switch", "distill", "refine"]


class EvaluationStatesRead(AssertionError):
    pass


def forbid_evaluation_states(monkeypatch):
    def refuse(*args, **kwargs):
        raise EvaluationStatesRead("a stage read the reported evaluation states")

    for module in (cocktail.systems, cocktail.systems.plant, cocktail.context):  # where it is defined, and imported
        monkeypatch.setattr(module, "evaluation_states", refuse)


def test_training_stages_never_touch_the_evaluation_states(tmp_path, monkeypatch):
    # refine with both candidates: its choice by certified share must be made on validation states too
    overrides = ["system=oscillator", "budget=smoke", "verifier=none", "refine.linear.enabled=true", "refine.iterations=4",
                 "refine.linear.iterations=4", "refine.eval_every=2", "refine.certified_tolerance=1.0"]
    forbid_evaluation_states(monkeypatch)
    for stage in TRAINING_STAGES:
        run(make_cfg(*overrides, f"stage={stage}"), tmp_path)
    assert (tmp_path / "distill" / "kappa_star.pt").is_file()
    card = json.loads((tmp_path / "refine" / "card.json").read_text())
    assert all("certified" in c["validation"] for c in card["candidates"].values())  # the proof was consulted
    with pytest.raises(EvaluationStatesRead):  # the guard is live: the evaluate stage does read them
        run(make_cfg(*overrides, "stage=evaluate"), tmp_path)


def test_validation_and_evaluation_sets_are_disjoint():
    cfg = make_cfg("system=threed")
    plant = make_plant(cfg.system)
    evaluation, validation = evaluation_states(plant, cfg.eval), validation_states(plant, cfg.eval)
    assert len(validation) == cfg.eval.num_validation_states
    assert not (evaluation.unsqueeze(1) == validation.unsqueeze(0)).all(-1).any()


def test_the_same_seed_for_both_sets_is_refused(tmp_path):
    from cocktail.config import ConfigError

    with pytest.raises(ConfigError, match="eval.validation_seed"):
        run(make_cfg("stage=plant", "eval.validation_seed=12345"), tmp_path)


def test_expert_snapshot_selection_never_touches_the_evaluation_states(tmp_path, monkeypatch):
    forbid_evaluation_states(monkeypatch)
    tiny = [f"expert.paper_b.train.{k}={v}" for k, v in
            (("total_frames", 2048), ("init_random_frames", 1024), ("frames_per_batch", 256), ("updates_per_batch", 2))]
    run(make_cfg("system=oscillator", "budget=smoke", "stage=experts", "expert=[paper_b]", *tiny), tmp_path)
    card = json.loads((tmp_path / "experts" / "paper_b.json").read_text())
    assert card["training"]["scored_snapshots"]  # the snapshots were scored (on the validation states)


def test_one_rule_picks_the_least_energy_among_the_equally_safe_and_the_iterates_agree():
    """The issue's case: a 9x-energy expert three validation states safer than A_S is not chosen, as a paired sign
    test cannot tell them apart (p = 1/8); five states apart it can (p = 1/32) and safety wins. The incremental
    Selection (a trainer's iterates) returns what choose() returns over all of them."""
    import random

    import torch

    from cocktail.metrics import Selection, choose, pack_flags, sign_test

    def scored(safe: list[bool], energy: float, level: float = 0.05) -> dict:
        flags = torch.tensor(safe)
        return {"safe_rate": flags.float().mean().item(), "energy": energy, "safe_states": pack_flags(flags),
                "same_safety_level": level}

    base = [True] * 480 + [False] * 20
    three, five = [False] * 3 + base[3:], [False] * 5 + base[5:]
    assert choose({"ddpg_a": scored(base, 599.0), "A_S": scored(three, 64.5)}) == "A_S"
    assert choose({"ddpg_a": scored(base, 599.0), "A_S": scored(five, 64.5)}) == "ddpg_a"
    assert choose({"ddpg_a": scored(base, 599.0, 1.0), "A_S": scored(three, 64.5, 1.0)}) == "ddpg_a"  # S_r alone
    # equally safe and as cheap (within 5 % of energy): the safer wins, not 0.2 % of energy (A_W∇, ddpg_a + lqr, seed 2)
    four = [False] * 4 + base[4:]
    assert choose({"start": scored(four, 63.6), "iteration 200": scored(base, 63.7)}) == "iteration 200"
    assert choose({"start": scored(four, 63.6), "iteration 200": scored(base, 70.0)}) == "start"
    # paired: the same 5-state gap is no evidence when the two also disagree on 20 other states (p(15, 10) = 0.21)
    swapped = [not x if 100 <= i < 110 or 480 <= i < 490 else x for i, x in enumerate(five)]
    assert sum(swapped) == sum(five) and choose({"a": scored(base, 9.0), "b": scored(swapped, 1.0)}) == "b"
    assert sign_test(3, 0) == 1 / 8 and sign_test(0, 4) == 1.0 and sign_test(0, 0) == 1.0
    assert choose({"a": {"safe_rate": 1.0, "energy": float("nan")}, "b": {"safe_rate": 1.0, "energy": 3.0}}) == "b"
    rng = random.Random(0)
    for _ in range(100):
        offered = {f"it {i}": scored([rng.random() < 0.97 for _ in range(200)], rng.uniform(1, 9)) for i in range(12)}
        sel = Selection()
        for name, m in offered.items():
            sel.offer(name, m, name)
        assert sel.chosen[0] == choose(offered) == sel.chosen[2]


def test_paired_flags_of_other_states_are_refused():
    import pytest
    import torch

    from cocktail.metrics import choose, pack_flags

    a = {"safe_rate": 1.0, "energy": 1.0, "safe_states": pack_flags(torch.ones(16, dtype=torch.bool)),
         "same_safety_level": 0.05}
    for other in (24, 13):  # 13 flags fill the same two bytes as 16: the count tells them apart
        b = {**a, "safe_states": pack_flags(torch.ones(other, dtype=torch.bool))}
        with pytest.raises(ValueError, match="same states"):
            choose({"a": a, "b": b})
