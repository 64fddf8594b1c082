"""Structured configs: the schema every YAML under ``conf/`` is merged into.

Hydra merges each YAML into these dataclasses, so an unknown key (a typo) or a value of the wrong type is refused
at composition time by OmegaConf. Values that are well-typed but impossible (a negative sampling period, an empty
safe set, an initial set outside the safe set, an unknown choice) are refused by :func:`cocktail.validate.validate`,
which names the offending key. This package is the ground floor: it imports no other ``cocktail`` module. One file
per part of the config: ``system`` (the plant), ``training`` (the trainers), ``verify`` (evaluation and verifiers),
``base`` (what they share); every schema is reached as ``cocktail.config.X``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path

from hydra.core.config_store import ConfigStore
from omegaconf import MISSING, DictConfig, OmegaConf

# re-exported: ``from cocktail.config import X`` reaches every schema
from cocktail.config.base import Box, ConfigError, HalfSpace, refuse_unknown_keys, require, require_box, unknown_keys  # noqa: F401 (re-exported)
from cocktail.config.system import GymConfig, RewardConfig, SystemConfig  # noqa: F401 (re-exported)
from cocktail.config.training import (  # noqa: F401 (re-exported)
    TRAINING_LENGTHS,
    ClosedLoopConfig,
    DDPGConfig,
    DirectConfig,
    DistillConfig,
    ExpertConfig,
    ExpertsStageConfig,
    GradientFreeConfig,
    LinearCandidateConfig,
    LqrNetworkConfig,
    MixGradientConfig,
    PPOConfig,
    RefineConfig,
    SnapshotConfig,
    scale_training,
)
from cocktail.config.verify import (  # noqa: F401 (re-exported)
    AttackConfig,
    BernsteinConfig,
    CertifiedConfig,
    EvalConfig,
    InvariantConfig,
    ReachConfig,
    ReportConfig,
    VerifierConfig,
)


class Stage(str, Enum):
    all = "all"
    plant = "plant"
    experts = "experts"
    switch = "switch"
    mix = "mix"
    distill = "distill"
    refine = "refine"
    direct = "direct"
    evaluate = "evaluate"
    export = "export"
    verify = "verify"
    report = "report"


@dataclass
class Config:
    system: SystemConfig = MISSING
    reward: RewardConfig = field(default_factory=RewardConfig)
    expert: dict[str, ExpertConfig] = field(default_factory=dict)
    attack: dict[str, AttackConfig] = field(default_factory=dict)
    verifier: VerifierConfig = field(default_factory=VerifierConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    report: ReportConfig = field(default_factory=ReportConfig)
    experts: ExpertsStageConfig = field(default_factory=ExpertsStageConfig)
    mix: PPOConfig = field(default_factory=PPOConfig)
    mix_gradient: MixGradientConfig = field(default_factory=MixGradientConfig)
    switch: PPOConfig = field(default_factory=PPOConfig)
    distill: DistillConfig = field(default_factory=DistillConfig)
    refine: RefineConfig = field(default_factory=RefineConfig)
    direct: DirectConfig = field(default_factory=DirectConfig)
    stage: Stage = Stage.all
    seed: int = 0
    num_threads: int = 1
    parallel: bool = True  # stage=all: a second process beside mix -> distill -> refine (cocktail/lanes.py)
    fresh: bool = False  # stage=all into an existing run dir: discard its finished stages instead of resuming
    # the length of every trainer that makes kappa* times this (PPO's frames, the closed-loop iterations, the
    # distillation's steps: cocktail.config.TRAINING_LENGTHS; not the direct baseline's); budget=fast sets 0.5
    # (docs/benchmarks.md: what it saves and costs)
    train_scale: float = 1.0


ZOO = Path(__file__).resolve().parents[1] / "zoo"


def register() -> None:
    """Register the schemas (``conf/config.yaml`` lists ``base_config`` first) and resolvers."""
    cs = ConfigStore.instance()
    cs.store(name="base_config", node=Config)
    if not OmegaConf.has_resolver("cocktail.zoo"):
        OmegaConf.register_new_resolver("cocktail.zoo", lambda: str(ZOO))


def to_container(cfg: DictConfig) -> dict:
    """Plain-dict copy of a config, for checkpoints and cards."""
    return OmegaConf.to_container(cfg, resolve=True, enum_to_str=True)
