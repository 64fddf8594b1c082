"""The trainers' schemas: experts (DDPG), mixing (PPO), distillation and the closed-loop trainers."""

from __future__ import annotations

import copy
from dataclasses import dataclass, field
from typing import Optional

from omegaconf import II, MISSING, DictConfig, OmegaConf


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
    eval_every: int = 10  # iterations between evaluations on the validation states
    # stop after this many evaluations without a better iterate (None: all iterations); 10 gave every default run's
    # PPO trainers the iterate the whole run chose, on 0-50 % fewer frames (docs/benchmarks.md, "Early stopping")
    patience: Optional[int] = 10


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
    patience: Optional[int] = None  # stop after this many validations without a better iterate (None: all iterations)
    seed: int = II("seed")  # the run's seed, so that seeds 0-2 show the training's own spread


@dataclass
class LinearCandidateConfig:
    """refine's linear kappa*, started at the plant's LQR: refine's settings but these (cocktail/provable.py)."""

    enabled: bool = False
    iterations: int = 150
    lr: float = 1.0  # an Adam step moves each weight by up to lr, and the LQR's weights reach 34 (docs/verification.md)
    energy_weight: float = 10.0
    attack_frac: float = 0.05  # FGSM at the certificate's budget: robust where it is proved, not beyond


@dataclass
class LqrNetworkConfig:
    """refine's neural candidate started at the plant's LQR: a ReLU network equal to the LQR on every observation the
    LQR's trajectories from X0 visit (``cocktail.provable.lqr_network``), refined with refine's settings but these.
    Its neurons start stable, which a reachable-set proof pays nothing for; the stability term keeps most of them so
    where the trajectories go, while the energy term bends it (docs/verification.md, "Cartpole")."""

    enabled: bool = False
    hidden: Optional[list[int]] = None  # its widths; None: kappa*'s (distill.hidden)
    # every neuron active on this x the box the LQR's trajectories visit (below 1: kinks inside it, and the start is
    # the LQR only on that share)
    margin: float = 1.5
    lr: float = 3e-2
    # a strong energy term, chosen on cartpole (docs/verification.md)
    energy_weight: float = 80.0
    eval_every: int = 10
    stability_weight: float = 30.0
    # no FGSM iterations (refine's 0.5): alternating two objectives swung its energy by 10 % between validations, and
    # without them it settles 3 N-steps cheaper on cartpole at 2 points of certificate (docs/verification.md)
    adversarial: float = 0.0


@dataclass
class GradientFreeConfig:
    """Refinement without gradients where the plant gives none (a Gymnasium env, a non-differentiable user plant):
    CMA-ES (separable) over kappa*'s weights through the plant's batched step (``cocktail/evolve.py``)."""

    enabled: bool = True
    generations: int = 30
    population: int = 12  # candidates per generation, rolled out together
    states: int = 64  # training states per candidate, drawn afresh from X0 each generation (never validation's)
    sigma: float = 0.05  # the initial step size, in units of the weights' root mean square
    energy_weight: float = 0.01  # the cost: the share of the horizon spent outside X, plus this x the energy / (T u_max)
    eval_every: int = 5  # generations between offers of the distribution's mean to the selection on validation
    seed: int = 0
    # an attack of cfg.attack (one that needs no plant gradient: noise, fgsm, pgd) the cost also rolls every candidate
    # out under, at the budget attack_eps, weighted by attack_weight, so that CMA-ES does not buy clean safety with
    # robustness (which refine's guard would then refuse); None: the cost sees no attack, at half the rollouts
    attack: Optional[str] = "pgd"
    attack_eps: float = 0.1
    attack_weight: float = 1.0
    # means refine's robustness test may refuse (each refused one leaves the selection) before the start comes back
    guard_tries: int = 3


@dataclass
class RefineConfig(ClosedLoopConfig):
    lr: float = 1e-2  # a fine-tuning step, below direct's from-scratch one
    energy_start: float = 0.0  # the distilled student is already safe: no safety-only phase
    adversarial: float = 0.5
    teacher_weight: float = 0.1
    # below kappa_D's L: kappa* stays the smoother, more verifiable of the two (the paper's claim)
    lipschitz_budget: Optional[float] = 0.95
    linear: LinearCandidateConfig = field(default_factory=LinearCandidateConfig)
    lqr_network: LqrNetworkConfig = field(default_factory=LqrNetworkConfig)
    # certified shares of the validation states within which two equally safe kappa* candidates count as equal
    certified_tolerance: float = 0.003
    gradient_free: GradientFreeConfig = field(default_factory=GradientFreeConfig)  # where no gradient flows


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


@dataclass
class ExpertsStageConfig:
    retrain: bool = False  # stage=all: train the neural experts instead of loading the zoo
    install_dir: Optional[str] = None  # stage=experts: also write the experts here (a checkout's cocktail/zoo/<system>)
    max_frames: Optional[int] = None  # a cap on every DDPG expert's train.total_frames (budget=smoke sets it)


# the lengths of the trainers that make kappa*: what ``train_scale`` multiplies (``budget=fast`` halves them). The
# ``direct`` baseline keeps its own: at half length the oscillator's stops before its energy settles (2-3x the
# energy), and a weakened baseline would flatter kappa* (docs/benchmarks.md, "A fast budget")
TRAINING_LENGTHS = ("mix.total_frames", "switch.total_frames", "mix_gradient.iterations", "distill.steps",
                    "distill.dagger_steps", "refine.iterations", "refine.linear.iterations",
                    "refine.gradient_free.generations")


def scale_training(cfg: DictConfig) -> DictConfig:
    """A copy of ``cfg`` with the lengths of kappa*'s trainers (:data:`TRAINING_LENGTHS`) times ``cfg.train_scale``:
    PPO's frames to a whole number of its batches, every length at least one batch or iteration. Taken once, where a
    run starts (:func:`cocktail.schedule.run`), so the run dir's ``stages/config.json`` holds the lengths it trained
    for."""
    scale = float(cfg.train_scale)
    if scale == 1.0:
        return cfg
    cfg = copy.deepcopy(cfg)
    for key in TRAINING_LENGTHS:
        section, name = key.rsplit(".", 1)
        unit = int(OmegaConf.select(cfg, f"{section}.frames_per_batch")) if name == "total_frames" else 1
        OmegaConf.update(cfg, key, max(1, round(int(OmegaConf.select(cfg, key)) * scale / unit)) * unit)
    return cfg
