import pytest
from conftest import SYSTEMS, make_cfg
from hydra.errors import ConfigCompositionException, MissingConfigException
from omegaconf.errors import ValidationError

from cocktail.config import ConfigError
from cocktail.schedule import run
from cocktail.validate import validate


@pytest.mark.parametrize("system", SYSTEMS)
def test_shipped_systems_validate(system):
    validate(make_cfg(f"system={system}"))


@pytest.mark.parametrize(
    "override, key",
    [
        ("system.tau=-1", "system.tau"),
        ("system.horizon=0", "system.horizon"),
        ("system.safe.low=[2.0,-2.0]", "system.safe"),
        ("system.init.high=[3.0,2.0]", "system.init"),
        ("system.disturbance=[0.1]", "system.disturbance"),
        ("system.control.low=[30.0]", "system.control"),
        ("reward.punishment=5", "reward.punishment"),
        ("direct.output=sigmoid", "direct.output"),
        ("refine.linear.iterations=0", "refine.linear.iterations"),
        ("refine.linear.attack_frac=-0.1", "refine.linear.attack_frac"),
        ("refine.linear.lr=0", "refine.linear.lr"),
        ("verifier.certified.max_cells=0", "verifier.certified.max_cells"),
        ("eval.max_attack_steps=0", "eval.max_attack_steps"),
        ("refine.patience=0", "refine.patience"),
        ("mix.patience=0", "mix.patience"),
        ("refine.lqr_network.margin=0", "refine.lqr_network.margin"),
        ("refine.lqr_network.energy_weight=-1", "refine.lqr_network.energy_weight"),
        ("refine.lqr_network.adversarial=1.5", "refine.lqr_network.adversarial"),
        ("verifier.bernstein.max_points=0", "verifier.bernstein.max_points"),
        ("verifier.bernstein.max_partitions=0", "verifier.bernstein.max_partitions"),
        ("refine.lqr_network.enabled=true refine.lqr_network.hidden=[64,1]", "refine.lqr_network.hidden"),
        ("train_scale=0", "train_scale"),
        ("system=inverted_pendulum refine.gradient_free.attack=fgsmm", "refine.gradient_free.attack"),
        ("system=inverted_pendulum refine.gradient_free.attack=safety", "refine.gradient_free.attack"),
        ("refine.gradient_free.attack_weight=-1", "refine.gradient_free.attack_weight"),
        ("refine.gradient_free.attack_eps=-0.1", "refine.gradient_free.attack_eps"),
        ("refine.gradient_free.guard_tries=0", "refine.gradient_free.guard_tries"),
    ],
)
def test_impossible_values_name_the_key(override, key):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        validate(make_cfg(*override.split()))


@pytest.mark.parametrize("override", ["system.taux=1", "system.horizon=abc", "stage=bogus", "system=nosuch"])
def test_typos_and_wrong_types_are_refused_at_composition(override):
    with pytest.raises((ConfigCompositionException, MissingConfigException, ValidationError)):
        make_cfg(override)


@pytest.mark.parametrize("override, key", [("+system.taux=1", "system.taux"), ("+distill.pp=3", "distill.pp"),
                                           ("+expert.ddpg_a.pth=x", "expert.ddpg_a.pth")])
def test_a_typo_added_with_plus_is_refused_naming_the_key(override, key):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.") + ": not a setting"):
        validate(make_cfg(override))
    # a free-form dict (a plant's parameters) takes new keys; the plant's function then refuses one it does not take
    with pytest.raises(ConfigError, match="unexpected keyword argument 'k'"):
        validate(make_cfg("+system.params.k=1"))


def test_unbounded_X_needs_attack_scale():
    with pytest.raises(ConfigError, match="system.attack_scale"):
        validate(make_cfg("system=cartpole", "system.attack_scale=null"))


def test_plant_stage_runs(tmp_path):
    out = run(make_cfg("system=oscillator", "stage=plant", "eval.num_initial_states=50"), tmp_path)
    assert 0.0 <= out["plant"]["safe_rate"] <= 1.0
    assert any(tmp_path.joinpath("tensorboard").iterdir())


def test_the_linear_candidate_trains_with_refines_settings_but_those_it_sets_itself():
    from cocktail.provable import candidate_settings

    cfg = make_cfg("system=cartpole", "seed=3", "refine.margin=0.2", "refine.iterations=11", "refine.linear.iterations=7")
    settings = candidate_settings(cfg.refine, "linear")
    assert settings.iterations == 7 and cfg.refine.iterations == 11  # its own, and refine's left alone
    assert settings.margin == 0.2 and settings.teacher_weight == cfg.refine.teacher_weight  # refine's where it sets none
    assert settings.energy_weight == cfg.refine.linear.energy_weight != cfg.refine.energy_weight
    assert settings.lr == cfg.refine.linear.lr != cfg.refine.lr
    assert settings.seed == 3  # the run's seed, resolved
    lqr = candidate_settings(cfg.refine, "lqr_network")  # no FGSM iterations where refine's network has half
    assert lqr.adversarial == 0 < cfg.refine.adversarial and lqr.energy_weight == cfg.refine.lqr_network.energy_weight


@pytest.mark.parametrize("override, key", [("seed=-1", "seed"), ("expert=[]", "expert")])
def test_a_refused_value_leaves_nothing_that_blocks_the_corrected_run(override, key, tmp_path):
    with pytest.raises(ConfigError, match=key):
        run(make_cfg("system=oscillator", "stage=plant", "eval.num_initial_states=50", override), tmp_path)
    assert not (tmp_path / "stages").exists() and not (tmp_path / "tensorboard").exists()
    assert run(make_cfg("system=oscillator", "stage=plant", "eval.num_initial_states=50"), tmp_path)["plant"]


def test_an_expert_named_twice_is_refused_before_hydra_composes():
    from cocktail.cli import check_group_options

    with pytest.raises(ConfigError, match="ddpg_a more than once"):
        check_group_options(["system=oscillator", "expert=[ddpg_a,ddpg_a]"])
    check_group_options(["system=oscillator", "expert=[ddpg_a,lqr]"])


def test_train_scale_multiplies_every_trainers_length_and_leaves_the_rest():
    from cocktail.config import TRAINING_LENGTHS, scale_training
    from cocktail.schedule import fingerprint

    cfg = make_cfg("system=cartpole", "budget=fast", "mix.total_frames=100000")  # cartpole's tuning sets its own
    fast = scale_training(cfg)
    assert cfg.train_scale == 0.5 and cfg.refine.iterations == 150  # the composed config is left as it was
    assert fast.refine.iterations == 75 and fast.distill.steps == cfg.distill.steps // 2
    assert fast.direct.iterations == cfg.direct.iterations == 500  # the baseline keeps its length
    assert fast.mix.total_frames == 16 * 3200  # 50,000 to a whole number of PPO batches
    before, after = fingerprint(cfg), fingerprint(fast)
    assert {k for k in before if before[k] != after[k]} == set(TRAINING_LENGTHS)
    assert scale_training(make_cfg("system=cartpole", "train_scale=0.001")).mix.total_frames == 3200  # one batch
    assert scale_training(make_cfg("system=oscillator")).refine.iterations == 300  # 1: untouched


def test_a_run_records_the_lengths_it_trained_for(tmp_path):
    from cocktail.io import load_json

    run(make_cfg("system=oscillator", "stage=plant", "eval.num_initial_states=50", "train_scale=0.5"), tmp_path)
    saved = load_json(tmp_path / "stages" / "config.json")
    assert saved["train_scale"] == 0.5 and saved["refine.iterations"] == 150 and saved["distill.steps"] == 10_000
