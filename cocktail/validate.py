"""Validation of a composed config: every value and every choice, before any stage runs.

The schema (:mod:`cocktail.config`) refuses unknown keys and wrong types; this module refuses well-typed but
impossible values and names the key. It sits above the registries it checks choices against (expert kinds, attacks,
losses, verifiers), so that none of them has to import it: the pipeline (:mod:`cocktail.schedule`) calls
:func:`validate`; the ``cocktail.verify`` entry point the part of it that it reads
(:func:`cocktail.verify.run.validate_for_verification`), so it needs nothing from above its floor.
"""

from __future__ import annotations

from omegaconf import DictConfig

from cocktail.attacks import ATTACKS, attack_without_plant_gradient
from cocktail.config import ConfigError, RewardConfig, require
from cocktail.distill import LOSSES as DISTILL_LOSSES
from cocktail.experts import EXPERTS
from cocktail.ppo import LOSSES as PPO_LOSSES
from cocktail.provable import candidate_settings, lqr_network_widths
from cocktail.verify.run import validate_for_verification


def validate(cfg: DictConfig) -> None:
    """Validate a composed config; raises :class:`ConfigError` naming the key.

    Choices (expert kinds, attack kinds, losses, verifiers) are checked against their registries, the one list of
    each.
    """
    validate_for_verification(cfg)  # the keys, the plant, seed and threads, the evaluation set, the verifiers
    require(cfg.train_scale > 0, "train_scale", "must be > 0 (it multiplies the length of kappa*'s trainers)")
    require(len(cfg.expert) > 0, "expert", "names no expert: give at least one, e.g. expert=[ddpg_a,ddpg_b]")
    require(cfg.report.region_cells >= 2, "report.region_cells", "must be >= 2 (cells per side of Fig. 4's grid)")
    require(cfg.eval.num_validation_states > 0, "eval.num_validation_states", "must be > 0")
    require(cfg.eval.past_horizon >= 0, "eval.past_horizon", "must be >= 0 (horizons to simulate; 0 or 1: none)")
    require(cfg.eval.max_attack_steps is None or cfg.eval.max_attack_steps >= 1, "eval.max_attack_steps",
            "must be >= 1, or null for each attack's own steps")
    require(cfg.eval.validation_seed != cfg.eval.seed, "eval.validation_seed",
            "must differ from eval.seed (selection must not see the evaluation states)")
    require(cfg.reward.punishment < 0, "reward.punishment", "must be negative (a punishment)")
    require(cfg.reward.control_weight >= 0, "reward.control_weight", "must be >= 0 so h decreases in |u|")
    require(cfg.reward.state_weight >= 0, "reward.state_weight", "must be >= 0")
    for name, expert in cfg.expert.items():
        validate_expert(expert, f"expert.{name}", cfg.system)
    for key in ("mix", "switch"):
        validate_ppo(cfg[key], key)
    validate_distill(cfg.distill, len(cfg.system.state_names))
    for key in ("refine", "direct", "mix_gradient"):
        validate_closed_loop(cfg[key], key)
    # the LQR-started candidates' own settings over refine's (already checked), by the same rules
    for key in ("linear", "lqr_network"):
        validate_closed_loop(candidate_settings(cfg.refine, key), f"refine.{key}")
    require(cfg.refine.lqr_network.margin > 0, "refine.lqr_network.margin", "must be > 0")
    require(not cfg.refine.lqr_network.enabled or min(lqr_network_widths(cfg), default=0) >= len(cfg.system.state_names),
            "refine.lqr_network.hidden", "every width must be >= the state's dimension (the LQR is inverted through)")
    require(cfg.direct.activation in ("relu", "tanh", "sigmoid"), "direct.activation", "must be relu, tanh or sigmoid")
    require(cfg.direct.output in ("linear", "tanh"), "direct.output", "must be linear or tanh")
    require(all(h > 0 for h in cfg.direct.hidden), "direct.hidden", "layer widths must be > 0")
    _validate_gradient_free(cfg)
    for name, attack in cfg.attack.items():
        key = f"attack.{name}"
        ATTACKS.check(attack.kind, f"{key}.kind", ConfigError)
        require(len(attack.eps) > 0 and all(e >= 0 for e in attack.eps), f"{key}.eps", "needs budgets >= 0")
        require(attack.steps > 0 and attack.horizon > 0, f"{key}.steps", "steps and horizon must be > 0")
        require(0 <= attack.start <= 1, f"{key}.start", "is a fraction of the box, in [0, 1]")


def _validate_gradient_free(cfg) -> None:
    """refine.gradient_free's attack: checked here where the plant is known to be a black box (a Gymnasium env),
    elsewhere (a torch plant that turns out not differentiable) where refine takes that path
    (:func:`cocktail.attacks.attack_without_plant_gradient`): a run that never takes it need not run that attack."""
    es, key = cfg.refine.gradient_free, "refine.gradient_free"
    for name in ("attack_eps", "attack_weight"):
        require(es[name] >= 0, f"{key}.{name}", "must be >= 0")
    require(es.guard_tries >= 1, f"{key}.guard_tries", "must be >= 1 (means the robustness test may be asked of)")
    if cfg.system.gym is not None and es.enabled:
        attack_without_plant_gradient(cfg, es.attack, f"{key}.attack")


def validate_distill(d, n: int) -> None:
    DISTILL_LOSSES.check(d.robust, "distill.robust", ConfigError)
    require(d.activation in ("relu", "tanh", "sigmoid"), "distill.activation", "must be relu, tanh or sigmoid")
    require(len(d.hidden) > 0 and all(h > 0 for h in d.hidden), "distill.hidden", "needs positive layer widths")
    require(0 <= d.p <= 1, "distill.p", f"is a probability, got {d.p}")
    require(len(d.strengths) > 0 and all(0 < x <= 1 / max(d.p, 1e-12) for x in d.strengths), "distill.strengths",
            "needs at least one strength > 0 (a strength times distill.p stays a probability)")
    require(d.l2 >= 0, "distill.l2", "must be >= 0")
    if d.delta is not None:
        require(len(d.delta) == n and all(x >= 0 for x in d.delta), "distill.delta", f"needs {n} values >= 0")
    require(d.delta_frac >= 0, "distill.delta_frac", "must be >= 0")
    for name in ("pgd_steps", "num_rollouts", "steps", "batch_size", "dagger_steps"):
        require(d[name] > 0, f"distill.{name}", "must be > 0")
    require(d.dagger_rounds >= 0, "distill.dagger_rounds", f"must be >= 0 (0: one-shot distillation), got {d.dagger_rounds}")


def validate_closed_loop(c, key: str) -> None:
    for name in ("iterations", "batch_size", "eval_every", "lr", "sharpness", "grad_clip", "stability_frac",
                 "saveable_pool"):
        require(c[name] > 0, f"{key}.{name}", "must be > 0")
    _require_patience(c, key)
    for name in ("energy_weight", "teacher_weight", "lipschitz_weight", "attack_frac", "settle_weight",
                 "stability_weight", "exit_weight"):
        require(c[name] >= 0, f"{key}.{name}", "must be >= 0")
    for name in ("energy_start", "adversarial", "margin"):
        require(0 <= c[name] <= 1, f"{key}.{name}", "is a fraction, in [0, 1]")
    for name in ("lipschitz_budget", "truncate"):
        require(c[name] is None or c[name] > 0, f"{key}.{name}", "must be > 0 (or null for none)")


def _require_patience(c, key: str) -> None:
    require(c.patience is None or c.patience >= 1, f"{key}.patience",
            "must be >= 1 (evaluations without a better iterate), or null to run every iteration")


def validate_ppo(t, key: str) -> None:
    PPO_LOSSES.check(t.loss, f"{key}.loss", ConfigError)
    _require_patience(t, key)
    require(t.lr_schedule in ("linear", "constant"), f"{key}.lr_schedule", "must be 'linear' or 'constant'")
    require(t.activation in ("relu", "tanh", "sigmoid"), f"{key}.activation", "must be relu, tanh or sigmoid")
    require(t.bound > 0, f"{key}.bound", "A_B must be > 0")
    require(abs(t.init_weight) < t.bound, f"{key}.init_weight", "must lie strictly inside [-bound, bound]")
    require(t.init_std > 0, f"{key}.init_std", "must be > 0")
    for name in ("total_frames", "num_envs", "frames_per_batch", "epochs", "minibatch_size", "eval_every"):
        require(t[name] > 0, f"{key}.{name}", "must be > 0")
    require(t.frames_per_batch % t.num_envs == 0, f"{key}.frames_per_batch", "must be a multiple of num_envs")
    require(t.minibatch_size <= t.frames_per_batch, f"{key}.minibatch_size", "must be <= frames_per_batch")
    require(0 < t.gamma <= 1 and 0 <= t.lmbda <= 1, f"{key}.gamma", "gamma in (0, 1] and lmbda in [0, 1]")


def validate_expert(expert, key: str, system) -> None:
    EXPERTS.check(expert.kind, f"{key}.kind", ConfigError)
    EXPERTS[expert.kind].extra["check"](expert, key, system)
    if expert.train is not None:
        t = expert.train
        for field_name in ("total_frames", "num_envs", "frames_per_batch", "batch_size", "buffer_size"):
            require(getattr(t, field_name) > 0, f"{key}.train.{field_name}", "must be > 0")
        require(0 < t.gamma <= 1, f"{key}.train.gamma", "must be in (0, 1]")
        require(t.frames_per_batch % t.num_envs == 0, f"{key}.train.frames_per_batch", "must be a multiple of num_envs")
        unknown = set(t.reward) - set(RewardConfig.__dataclass_fields__)
        require(not unknown, f"{key}.train.reward", f"unknown reward keys {sorted(unknown)}")


