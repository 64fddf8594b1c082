"""Model selection never sees the reported evaluation states: only the evaluate and report stages read them."""

import json

import pytest
from conftest import make_cfg

import cocktail.context
import cocktail.metrics
from cocktail.metrics import evaluation_states, validation_states
from cocktail.schedule import run
from cocktail.systems import make_plant

TRAINING_STAGES = ["plant", "mix", "switch", "distill", "refine"]


class EvaluationStatesRead(AssertionError):
    pass


def forbid_evaluation_states(monkeypatch):
    def refuse(*args, **kwargs):
        raise EvaluationStatesRead("a stage read the reported evaluation states")

    monkeypatch.setattr(cocktail.metrics, "evaluation_states", refuse)
    monkeypatch.setattr(cocktail.context, "evaluation_states", refuse)


def test_training_stages_never_touch_the_evaluation_states(tmp_path, monkeypatch):
    # refine with both candidates: its choice by certified share must be made on validation states too
    overrides = ["system=oscillator", "budget=smoke", "verifier=none", "refine.linear=true", "refine.iterations=4",
                 "refine.eval_every=2", "refine.certified_tolerance=1.0"]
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
    """The issue's case: a 9x-energy expert one validation state safer than A_S is not chosen; the incremental
    Selection (a trainer's iterates) returns what choose() returns over all of them, and keeps no hopeless one."""
    import random

    from cocktail.metrics import Selection, choose

    slack = 1 / 500
    assert choose({"ddpg_a": {"safe_rate": 0.988, "energy": 599.0, "slack": slack},
                   "A_S": {"safe_rate": 0.986, "energy": 64.5, "slack": slack}}) == "A_S"
    assert choose({"ddpg_a": {"safe_rate": 0.988, "energy": 599.0, "slack": slack},
                   "A_S": {"safe_rate": 0.980, "energy": 64.5, "slack": slack}}) == "ddpg_a"  # 4 states: safer wins
    assert choose({"a": {"safe_rate": 1.0, "energy": float("nan")}, "b": {"safe_rate": 1.0, "energy": 3.0}}) == "b"
    rng = random.Random(0)
    for _ in range(200):
        offered = {f"it {i}": {"safe_rate": rng.choice([0.97, 0.98, 0.982, 0.984, 0.99]), "energy": rng.uniform(1, 9),
                               "slack": slack} for i in range(12)}
        sel = Selection()
        for name, m in offered.items():
            sel.offer(name, m, name)
        assert sel.chosen[0] == choose(offered) == sel.chosen[2]
        best = max(m["safe_rate"] for m in offered.values())
        assert all(m["safe_rate"] >= best - slack - 1e-9 for m, _ in sel.kept.values())
