"""Structured configs: the schema every YAML under ``conf/`` is merged into.

Hydra merges each YAML into these dataclasses, so an unknown key (a typo) or a value of the wrong type is refused
at composition time by OmegaConf. Values that are well-typed but impossible (a negative sampling period, an empty
safe set, an initial set outside the safe set, an unknown choice) are refused by :func:`cocktail.validate.validate`,
which names the offending key. This module is the ground floor: it imports no other ``cocktail`` module.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path
from typing import Any, Optional

from hydra.core.config_store import ConfigStore
from omegaconf import II, MISSING, DictConfig, OmegaConf


class ConfigError(ValueError):
    """A configuration value that is well-typed but impossible."""


@dataclass
class Box:
    """An axis-aligned box ``{x : low <= x <= high}``; ``.inf`` leaves a side open."""

    low: list[float] = MISSING
    high: list[float] = MISSING


@dataclass
class RewardConfig:
    """The paper's reward: ``punishment`` outside X, else ``h(|u|)``.

    ``h(u) = alive - control_weight * |u|_1 / max|u_max| - state_weight * mean_j((s_j/halfwidth_j)^2)`` (the mean
    over the dimensions where X is bounded) is decreasing in ``|u|``; ``state_weight`` is 0 for mixing (the paper's
    h depends on u only) and is one of the hyper-parameters the DDPG experts vary.
    """

    punishment: float = -100.0
    alive: float = 1.0
    control_weight: float = 2.0
    state_weight: float = 0.0


@dataclass
class GymConfig:
    """A Gymnasium environment as the plant (``cocktail/systems/gym.py``): stepped from the states Cocktail gives it,
    so evaluation, validation and every attack run from fixed states, as for every plant."""

    id: str = MISSING  # a registered id ("InvertedPendulum-v5"), or "package.module:Class" of an env of your own
    kwargs: dict[str, Any] = field(default_factory=dict)  # passed to gymnasium.make / the class
    state: Optional[str] = None  # how the state is read and set: hook, mujoco or classic (systems/gym.py); None: detected


@dataclass
class SystemConfig:
    """A plant: ``s' = dynamics(s, clip(u, control), tau, **params) + w``, or, for a continuous-time plant,
    ``s' = flow of ds/dt = ode(s, u, **params) over tau + w`` (u held over the period; RK4 with ``substeps`` steps
    in simulation, a sound enclosure of the exact flow in verification: ``cocktail/systems/ode.py``). ``w`` is
    uniform in ``[-disturbance, disturbance]`` (per state dimension), sampled fresh at every step."""

    name: str = MISSING
    # exactly one (dotted paths): a step f(state, u, tau, **params) -> next state, or an ODE f(state, u, **p) -> ds/dt
    dynamics: Optional[str] = None
    ode: Optional[str] = None
    gym: Optional[GymConfig] = None  # or a Gymnasium env: a black box (no gradients, no formal verification)
    # a Gymnasium plant's observation if not its state (dotted path: state [B, n] -> obs [B, k]); X stays in states
    observation: Optional[str] = None
    substeps: int = 10  # ode: integration substeps per control period
    state_names: list[str] = MISSING
    tau: float = MISSING
    horizon: int = MISSING  # T: trajectories are truncated after T steps
    safe: Box = field(default_factory=Box)  # X
    init: Box = field(default_factory=Box)  # X0
    control: Box = field(default_factory=Box)  # U
    disturbance: list[float] = MISSING
    params: dict[str, float] = field(default_factory=dict)
    # per-dimension scale of observation attacks (eps is a fraction of it; one per observed value); None: X's half-width
    attack_scale: Optional[list[float]] = None
    energy_unit: Optional[float] = None  # energy is also reported divided by this unit (the paper's cartpole: 30 N)
    paper_experts: Optional[list[float]] = None  # paper_a / paper_b's validation S_r (Table I's, where reachable)
    # a plant's own proof of unsaveable states, tighter than intervals (dotted path: f(plant, states [B, n]) -> [B])
    unsaveable: Optional[str] = None


@dataclass
class SnapshotConfig:
    """Which DDPG training snapshot becomes the expert: by default the last one; with ``safe_rate``, among the
    snapshots whose validation S_r is within ``tolerance`` of it (the paper's mediocre experts), the one that fails on
    the fewest validation states ``complement`` (another expert, by name) fails on too, then the nearest; if none is
    within ``tolerance``, the nearest."""

    safe_rate: Optional[float] = None
    tolerance: float = 0.04  # one point of the paper's 5 left for validation-to-evaluation sampling error
    complement: Optional[str] = None
    every: int = 1  # batches between scored snapshots


@dataclass
class DDPGConfig:
    """How ``stage=experts`` trains a neural expert (TorchRL DDPG)."""

    hidden: list[int] = field(default_factory=lambda: [64, 64])
    activation: str = "relu"
    critic_hidden: list[int] = field(default_factory=lambda: [128, 128])
    seed: int = 0
    total_frames: int = 100_000
    num_envs: int = 64
    frames_per_batch: int = 1024
    init_random_frames: int = 4096
    updates_per_batch: int = 64
    batch_size: int = 256
    buffer_size: int = 200_000
    gamma: float = 0.99
    target_update: float = 0.005  # soft-update rate of the target networks
    lr_actor: float = 1e-3
    lr_critic: float = 1e-3
    checkpoint_every: int = 50  # batches between training checkpoints (used when a stage=all run can resume)
    noise_sigma: float = 0.1  # exploration noise std, as a fraction of the control bound, annealed to 0.1x
    # Overrides of the top-level ``reward`` for this expert (experts differ by reward weights).
    reward: dict[str, float] = field(default_factory=dict)
    snapshot: SnapshotConfig = field(default_factory=SnapshotConfig)


@dataclass
class ExpertConfig:
    kind: str = MISSING  # a kind of cocktail.experts.EXPERTS: mlp | onnx | sb3 | torchrl | polynomial | lqr
    # mlp / onnx / sb3 / torchrl: the file; ${cocktail.zoo:} is the package's shipped zoo.
    path: Optional[str] = None
    # polynomial: u = scale * sum_k coefficients[k] * prod_j s_j ** powers[k][j]
    coefficients: list[float] = field(default_factory=list)
    powers: list[list[int]] = field(default_factory=list)
    scale: float = 1.0
    # lqr: diagonals of Q and R for the plant linearised at the origin
    q: list[float] = field(default_factory=list)
    r: list[float] = field(default_factory=list)
    train: Optional[DDPGConfig] = None  # how ``stage=experts`` can (re)train an mlp expert
    # sb3 / torchrl: may the file be unpickled (which runs any code it holds)? Only for a file you trust
    trusted: bool = False


@dataclass
class PPOConfig:
    """PPO for the mixing policy (``mix``, A_W) and the switching policy (``switch``, A_S)."""

    loss: str = "klpen"  # cocktail.ppo.LOSSES: "klpen" (the paper's ratio * A - beta * KL) or "clip" (PPO-clip)
    hidden: list[int] = field(default_factory=lambda: [64, 64])
    activation: str = "tanh"
    bound: float = 2.0  # A_B: each weight in [-A_B, A_B] (the authors' release uses 2)
    init_weight: float = 0.25  # the weight every expert starts with (without warm_start)
    # A_W only: start PPO at the best single expert on validation (weight 1 on it) instead of init_weight everywhere.
    # Either way A_W is the best on validation among the PPO iterates, every expert and A_S (the paper's Proposition 1)
    warm_start: bool = False
    init_std: float = 0.5  # pre-tanh std of the initial Gaussian policy
    total_frames: int = 640_000
    num_envs: int = 64
    frames_per_batch: int = 3200
    epochs: int = 4
    minibatch_size: int = 640
    lr: float = 1e-3
    lr_schedule: str = "linear"  # "linear" decay to 0.1 lr, or "constant"
    gamma: float = 0.99
    lmbda: float = 0.95
    beta: float = 1.0  # initial KL weight (KLPENPPOLoss adapts it toward kl_target)
    kl_target: float = 0.01
    clip_epsilon: float = 0.2
    entropy_coeff: float = 1e-3
    critic_coeff: float = 0.5
    max_grad_norm: float = 1.0
    eval_every: int = 10  # iterations between evaluations on the fixed evaluation set


@dataclass
class DistillConfig:
    """Robust distillation of A_W into a student MLP (kappa_D: ``direct``; kappa*: ``robust``)."""

    robust: str = "fgsm_prob"  # the loss of kappa*, from cocktail.distill.LOSSES: "fgsm_prob" (the paper's), "pgd"
    hidden: list[int] = field(default_factory=lambda: [25])
    activation: str = "relu"
    spectral_norm: bool = False  # Lipschitz-bounded layers (beyond the paper)
    p: float = 0.5  # probability that a minibatch is replaced by its FGSM perturbation
    l2: float = 1e-3  # lambda, weight of ||q||_2^2
    # kappa*'s robustness (p, l2, delta scaled together) tried in turn until kappa* is as safe as its teacher on
    # validation; none: the strongest as safe as the safest, kappa_D as 0 (cocktail.distill.robust_without_loss)
    strengths: list[float] = field(default_factory=lambda: [1.0, 0.5])
    delta: Optional[list[float]] = None  # Delta per state dimension; None: delta_frac * attack scale
    delta_frac: float = 0.05
    pgd_steps: int = 5
    num_rollouts: int = 500  # initial states of the teacher's rollouts
    noisy_rollouts: bool = True  # as many again with observation noise in the Delta-box
    steps: int = 20_000
    dagger_rounds: int = 2  # DAgger rounds: roll the student out, label its visits with A_W, refit (0: one-shot)
    dagger_steps: int = 5_000
    batch_size: int = 256
    lr: float = 3e-3
    seed: int = II("seed")  # the run's seed


@dataclass
class ClosedLoopConfig:
    """Gradient through the differentiable closed loop (``cocktail.closed_loop``): the ``refine`` stage (kappa*
    fine-tuned from its distilled weights) and the ``direct`` baseline (a student trained from scratch)."""

    enabled: bool = True
    iterations: int = 300
    batch_size: int = 1024  # initial states per iteration, fresh from X0 (neither validation nor evaluation states)
    lr: float = 3e-3
    energy_weight: float = 1.0  # lambda, on sum_t |u|_1 / u_max / T
    energy_start: float = 0.3  # fraction of the iterations spent on safety alone before the energy term
    margin: float = 0.1  # the safety penalty starts at (1 - margin) of X's half-width
    sharpness: float = 20.0  # of the softplus penalty
    exit_weight: float = 0.0  # a trajectory's exit step is charged again for each step lost, times this
    adversarial: float = 0.0  # fraction of iterations on closed-loop FGSM observations
    attack_frac: float = 0.1  # their budget, as a fraction of system.attack_scale
    teacher_weight: float = 0.0  # weight of MSE(student, A_W) / u_max^2 on the distillation buffer's states
    settle_weight: float = 0.0  # of the settling term (cocktail.closed_loop.ClosedLoop.rollout: why it helps a proof)
    lipschitz_budget: Optional[float] = None  # refine: soft cap on L, as a multiple of kappa_D's L
    stability_weight: float = 0.0  # of relu_instability (cocktail.closed_loop): a kappa* provable under attack
    stability_frac: float = 0.1  # the half-width of its boxes, as a fraction of system.attack_scale
    lipschitz_weight: float = 1.0
    grad_clip: float = 1.0
    truncate: Optional[int] = None  # backpropagate through at most this many steps (None: all; docs/results.md)
    saveable_only: bool = False  # train on a pool of X0's states less those proved unsaveable (docs/results.md)
    saveable_pool: int = 8192  # its size, drawn once (threed: as good as 20,000); proofs cost most where start fails
    eval_every: int = 25  # iterations between validations (the starting controller is candidate 0)
    seed: int = II("seed")  # the run's seed, so that seeds 0-2 show the training's own spread


@dataclass
class LinearCandidateConfig:
    """refine's linear kappa*, started at the plant's LQR: refine's settings but these (cocktail/provable.py)."""

    enabled: bool = False
    iterations: int = 150
    lr: float = 1.0  # an Adam step moves each weight by up to lr, and the LQR's weights reach 34 (docs/verification.md)
    energy_weight: float = 10.0
    attack_frac: float = 0.05  # FGSM at the certificate's budget (docs/verification.md: 3 N-steps less than at 0.1)


@dataclass
class RefineConfig(ClosedLoopConfig):
    lr: float = 1e-2  # a fine-tuning step, below direct's from-scratch one
    energy_start: float = 0.0  # the distilled student is already safe: no safety-only phase
    adversarial: float = 0.5
    teacher_weight: float = 0.1
    # below kappa_D's L: kappa* stays the smoother, more verifiable of the two (the paper's claim)
    lipschitz_budget: Optional[float] = 0.95
    linear: LinearCandidateConfig = field(default_factory=LinearCandidateConfig)
    # certified shares of the validation states within which two equally safe kappa* candidates count as equal
    certified_tolerance: float = 0.003


@dataclass
class DirectConfig(ClosedLoopConfig):
    """The baseline without experts: a controller trained from scratch through the closed loop, of its own
    architecture (the frontier a user could reach without any expert, so not kappa*'s small ReLU student)."""

    iterations: int = 500
    hidden: list[int] = field(default_factory=lambda: [64, 64])
    activation: str = "tanh"
    output: str = "tanh"  # u = u_max * tanh(net(s)), a DDPG actor's bounded output (clip has no gradient); or linear


@dataclass
class MixGradientConfig(ClosedLoopConfig):
    """A_W's weights network trained by gradient through the closed loop, over the same fixed experts (A_W∇), from
    the A_W that PPO's selection handed over; on a differentiable plant only. The better of the two on validation
    (:func:`cocktail.metrics.choose`) is the teacher of the distillation."""

    iterations: int = 200
    batch_size: int = 128
    energy_start: float = 0.0  # it starts at a selected A_W, already safe: no safety-only phase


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
class AttackConfig:
    """A perturbation of the observed state (``conf/attack/``); eps is a fraction of ``system.attack_scale``."""

    kind: str = MISSING  # a kind of cocktail.attacks.ATTACKS: none | noise | fgsm | pgd | safety
    eps: list[float] = field(default_factory=lambda: [0.1, 0.15])
    steps: int = 1  # gradient steps (pgd, safety)
    horizon: int = 5  # safety: closed-loop steps looked ahead
    start: float = 0.1  # radius of the random start, as a fraction of the box (fgsm, safety)


@dataclass
class ReachConfig:
    # initial box; empty (not None, which OmegaConf cannot merge a dict into): X0 shrunk to init_frac of its size
    init: Box = field(default_factory=lambda: Box(low=[], high=[]))
    init_frac: float = 0.05
    steps: int = 20
    max_splits: int = 6  # rounds of bisecting the inconclusive initial sub-boxes
    max_generators: int = 40  # zonotope order reduction
    samples: int = 10_000  # simulated trajectories (falsification and tightness)
    # reach-avoid: also reach this box (empty: no target) at the last step (target_when: final), at any step (any) or
    # at every step (always) from step target_first on
    target: Box = field(default_factory=lambda: Box(low=[], high=[]))
    target_when: str = "final"
    target_first: int = 1
    # also split where the last reachable set is wider than this multiple of the simulated hull's (None: undecided only)
    tightness: Optional[float] = None


@dataclass
class BernsteinConfig:
    degree: int = 3
    target_frac: float = 0.05  # target error bound, as a fraction of the control bound u_max
    max_partitions: int = 4096
    region: str = "init"  # the box approximated: "init" (X0) or "safe" (X, where bounded)


@dataclass
class InvariantConfig:
    cells: int = 64  # grid cells per dimension of X


@dataclass
class CertifiedConfig:
    """The certified safe rate: X0 partitioned into cells, each proved safe for the whole horizon (or until it enters
    the certified invariant set) by reachability with splitting."""

    cells: int = 16  # grid cells per dimension of X0 before splitting
    # rounds of halving the cells not yet proved (the undecided ones and those holding the safe region's boundary)
    max_splits: int = 10
    max_boxes: int = 20_000  # cap on the boxes propagated in one round (shared evenly by the parts)
    parts: int = 2  # X0's cells dealt into parts, each proved on its own (parallel=true: a second process takes half)
    steps: Optional[int] = None  # None: the plant's horizon T
    counterexamples: int = 16  # trajectories per unproved box and round (all leave X: falsified, not split again)
    # observation attack budgets (fractions of system.attack_scale, the evaluation's attack model) also certified, each
    # a cell proved safe for every perturbation |delta_i| <= eps * attack_scale_i at every step
    eps: list[float] = field(default_factory=lambda: [0.05])
    # zonotope generators kept under attack (None: reach.max_generators): every step adds one symbol per attacked
    # component, and reducing them into a box is what loosens a slowly contracting loop's sets
    attack_generators: Optional[int] = None


@dataclass
class VerifierConfig:
    """Formal verification of single-network controllers (``conf/verifier/``: none, lipschitz, bernstein, reach,
    invariant, all)."""

    kinds: list[str] = field(default_factory=list)  # names of cocktail.verify.run.VERIFIERS
    # methods of the run dir (a method whose stage was skipped is skipped here too)
    controllers: list[str] = field(default_factory=lambda: ["kappa_D", "kappa_star", "direct"])
    path: Optional[str] = None  # or one controller file (.onnx or .pt) to verify instead
    memory_gb: float = 4.0  # no verifier run asks for more: the boxes are propagated in batches that fit
    reach: ReachConfig = field(default_factory=ReachConfig)
    bernstein: BernsteinConfig = field(default_factory=BernsteinConfig)
    invariant: InvariantConfig = field(default_factory=InvariantConfig)
    certified: CertifiedConfig = field(default_factory=CertifiedConfig)


@dataclass
class EvalConfig:
    """The reported evaluation set, and the separate validation set every model selection is made on."""

    num_initial_states: int = 500
    seed: int = 12345  # the evaluation set is shared by every method and run seed; read by the evaluate stage alone
    num_validation_states: int = 2000  # a paired test on 500 passes 0.8-point gaps as equal (docs/results.md)
    validation_seed: int = 2024  # another draw from X0: PPO iterates, students, refinement are selected on it
    # as safe as the safest unless a sign test on the validation states where one of the two fails rejects at this
    # level; of those, within 5 % of the least energy, the safest wins (metrics.choose); 1.0: validation S_r first
    same_safety_level: float = 0.05


@dataclass
class ReportConfig:
    """What the report's figures re-simulate."""

    region_cells: int = 50  # Fig. 4: cells per side of the 2-D slice of X0 each method is simulated from


@dataclass
class ExpertsStageConfig:
    retrain: bool = False  # stage=all: train the neural experts instead of loading the zoo
    install_dir: Optional[str] = None  # stage=experts: also write the experts here (a checkout's cocktail/zoo/<system>)
    max_frames: Optional[int] = None  # a cap on every DDPG expert's train.total_frames (budget=smoke sets it)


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


ZOO = Path(__file__).resolve().parent / "zoo"


def register() -> None:
    """Register the schemas (``conf/config.yaml`` lists ``base_config`` first) and resolvers."""
    cs = ConfigStore.instance()
    cs.store(name="base_config", node=Config)
    if not OmegaConf.has_resolver("cocktail.zoo"):
        OmegaConf.register_new_resolver("cocktail.zoo", lambda: str(ZOO))


def require(ok: bool, key: str, message: str) -> None:
    """Raise :class:`ConfigError` ``"key: message"`` unless ``ok``."""
    if not ok:
        raise ConfigError(f"{key}: {message}")


def require_box(box: Box, key: str, dim: int) -> None:
    """A box of ``dim`` values per side, no NaN, low < high in every dimension."""
    require(len(box.low) == dim, f"{key}.low", f"expected {dim} values, got {len(box.low)}")
    require(len(box.high) == dim, f"{key}.high", f"expected {dim} values, got {len(box.high)}")
    for i, (lo, hi) in enumerate(zip(box.low, box.high, strict=True)):
        require(not (math.isnan(lo) or math.isnan(hi)), key, f"dimension {i} is NaN")
        require(lo < hi, key, f"empty in dimension {i}: low={lo} >= high={hi}")


def to_container(cfg: DictConfig) -> dict:
    """Plain-dict copy of a config, for checkpoints and cards."""
    return OmegaConf.to_container(cfg, resolve=True, enum_to_str=True)
