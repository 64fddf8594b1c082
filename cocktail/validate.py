"""Validation of a composed config: every value and every choice, before any stage runs.

The schema (:mod:`cocktail.config`) refuses unknown keys and wrong types; this module refuses well-typed but
impossible values and names the key. It sits above the registries it checks choices against (expert kinds, attacks,
losses, verifiers), so that none of them has to import it: the pipeline (:mod:`cocktail.schedule`) and the
``cocktail.verify`` entry point call :func:`validate`.
"""

from __future__ import annotations

import dataclasses

from omegaconf import DictConfig, OmegaConf

from cocktail.attacks import ATTACKS
from cocktail.config import ConfigError, RewardConfig, require, require_box
from cocktail.distill import LOSSES as DISTILL_LOSSES
from cocktail.experts import EXPERTS
from cocktail.ppo import LOSSES as PPO_LOSSES
from cocktail.provable import linear_settings
from cocktail.systems import check_plant_function, validate_system
from cocktail.verify.run import VERIFIERS


def validate(cfg: DictConfig) -> None:
    """Validate a composed config; raises :class:`ConfigError` naming the key.

    Choices (expert kinds, attack kinds, losses, verifiers) are checked against their registries, the one list of
    each.
    """
    unknown = unknown_keys(cfg)
    require(not unknown, unknown[0] if unknown else "", "not a setting (a typo?); Hydra's '+key=value' adds keys the "
            "schema does not have, and nothing would read this one")
    validate_system(cfg.system)
    check_plant_function(cfg.system)
    require(cfg.num_threads > 0, "num_threads", "must be > 0")
    require(0 <= cfg.seed < 2**32, "seed", f"must be in [0, 2^32) (numpy's seeds), got {cfg.seed}")
    require(len(cfg.expert) > 0, "expert", "names no expert: give at least one, e.g. expert=[ddpg_a,ddpg_b]")
    require(cfg.eval.num_initial_states > 0, "eval.num_initial_states", "must be > 0")
    require(cfg.report.region_cells >= 2, "report.region_cells", "must be >= 2 (cells per side of Fig. 4's grid)")
    require(cfg.eval.num_validation_states > 0, "eval.num_validation_states", "must be > 0")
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
    # the linear candidate's own settings over refine's (already checked), by the same rules
    validate_closed_loop(linear_settings(cfg.refine), "refine.linear")
    require(cfg.direct.activation in ("relu", "tanh", "sigmoid"), "direct.activation", "must be relu, tanh or sigmoid")
    require(cfg.direct.output in ("linear", "tanh"), "direct.output", "must be linear or tanh")
    require(all(h > 0 for h in cfg.direct.hidden), "direct.hidden", "layer widths must be > 0")
    for kind in cfg.verifier.kinds:
        VERIFIERS.check(kind, "verifier.kinds", ConfigError)
    require(cfg.verifier.reach.steps > 0, "verifier.reach.steps", "must be > 0")
    require(cfg.verifier.memory_gb > 0, "verifier.memory_gb", "must be > 0 (GB a verifier run may allocate)")
    require(0 <= cfg.verifier.reach.target_first <= cfg.verifier.reach.steps, "verifier.reach.target_first",
            "must be a step of the horizon, in [0, verifier.reach.steps]")
    n = len(cfg.system.state_names)
    require(cfg.verifier.reach.max_generators >= n, "verifier.reach.max_generators",
            f"must be >= the state dimension ({n}): order reduction keeps at least one generator per state")
    c = cfg.verifier.certified
    require(c.cells > 0 and c.max_boxes > 0 and c.max_splits >= 0 and c.counterexamples >= 0,
            "verifier.certified", "cells and max_boxes must be > 0, max_splits and counterexamples >= 0")
    require(all(e >= 0 for e in c.eps), "verifier.certified.eps", "attack budgets must be >= 0")
    require(1 <= c.parts <= c.cells ** n, "verifier.certified.parts", f"must be in [1, cells^n = {c.cells ** n}]")
    require(c.attack_generators is None or c.attack_generators >= n, "verifier.certified.attack_generators",
            f"must be null or >= the state dimension ({n})")
    require(0 < cfg.verifier.reach.init_frac <= 1, "verifier.reach.init_frac", "must be in (0, 1]")
    require(cfg.verifier.bernstein.degree > 0, "verifier.bernstein.degree", "must be > 0")
    require(cfg.verifier.bernstein.region in ("init", "safe"), "verifier.bernstein.region", "is 'init' or 'safe'")
    require(cfg.verifier.invariant.cells > 1, "verifier.invariant.cells", "must be > 1")
    for key in ("init", "target"):
        box = cfg.verifier.reach[key]
        if len(box.low) or len(box.high):
            require_box(box, f"verifier.reach.{key}", len(cfg.system.state_names))
    require(cfg.verifier.reach.target_when in ("final", "any", "always"), "verifier.reach.target_when",
            "is 'final', 'any' or 'always'")
    require(cfg.verifier.reach.tightness is None or cfg.verifier.reach.tightness > 1, "verifier.reach.tightness",
            "must be > 1 (a multiple of the simulated hull's width) or null")
    for name, attack in cfg.attack.items():
        key = f"attack.{name}"
        ATTACKS.check(attack.kind, f"{key}.kind", ConfigError)
        require(len(attack.eps) > 0 and all(e >= 0 for e in attack.eps), f"{key}.eps", "needs budgets >= 0")
        require(attack.steps > 0 and attack.horizon > 0, f"{key}.steps", "steps and horizon must be > 0")
        require(0 <= attack.start <= 1, f"{key}.start", "is a fraction of the box, in [0, 1]")


def unknown_keys(node: DictConfig, prefix: str = "") -> list[str]:
    """Keys under ``node`` that its schema (the dataclass of each structured node) does not declare: what
    ``+system.taux=1`` or ``+distill.pp=3`` adds. Values of free-form dicts (``system.params``, ``expert``) are
    checked against their own element schema where they have one."""
    out = []
    schema = OmegaConf.get_type(node)
    declared = {f.name for f in dataclasses.fields(schema)} if dataclasses.is_dataclass(schema) else None
    for key in node.keys():
        if declared is not None and key not in declared:
            out.append(f"{prefix}{key}")
        elif isinstance(node[key], DictConfig):  # a section (a None-valued optional one has no keys)
            out += unknown_keys(node[key], f"{prefix}{key}.")
    return out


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
    for name in ("energy_weight", "teacher_weight", "lipschitz_weight", "attack_frac", "settle_weight",
                 "stability_weight", "exit_weight"):
        require(c[name] >= 0, f"{key}.{name}", "must be >= 0")
    for name in ("energy_start", "adversarial", "margin"):
        require(0 <= c[name] <= 1, f"{key}.{name}", "is a fraction, in [0, 1]")
    for name in ("lipschitz_budget", "truncate"):
        require(c[name] is None or c[name] > 0, f"{key}.{name}", "must be > 0 (or null for none)")


def validate_ppo(t, key: str) -> None:
    PPO_LOSSES.check(t.loss, f"{key}.loss", ConfigError)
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


