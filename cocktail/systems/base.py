"""The batched plant: a TorchRL ``EnvBase`` around a dynamics function.

The env is stateless in TorchRL's sense (like ``PendulumEnv``): the true state
travels in the tensordict under ``"state"``, and ``"observation"`` is what a
controller reads. Both are equal when the plant emits them; an attack transform
perturbs ``"observation"`` only, so the plant always evolves from the true state.
"""

from __future__ import annotations

import logging
from functools import partial
from typing import Callable

import torch
from hydra.utils import get_method
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from cocktail.affine import NotEnclosable
from cocktail.config import ConfigError, RewardConfig, SystemConfig
from cocktail.keys import KEYS
from cocktail.systems.box import Interval, clip_box
from cocktail.systems.checks import observation_map, validate_system
from cocktail.systems.gym import gym_step
from cocktail.systems.ode import flow_enclosure, rk4_step

log = logging.getLogger("cocktail")
# A state beyond this magnitude is treated as a numerical blow-up (unsafe).
OVERFLOW = 1e6


def _tensor(values, dtype=torch.float32) -> torch.Tensor:
    return torch.tensor(list(values), dtype=dtype)


class ControlSystem(EnvBase):
    """A discrete-time plant ``s' = f(s, clip(u, U), tau, **params) + w``, batched over ``[B]``.

    Build it with :func:`make_plant` (``system`` is a ``conf/system/*.yaml`` node or a :class:`SystemConfig`).

    Keys: ``action`` (the control u, any real value; the plant clips it to U),
    ``state`` (true state), ``observation`` (the state as a controller sees it),
    ``u`` (the applied, clipped control), ``safe`` (the state is inside X),
    ``step_count``. Leaving X terminates a trajectory (unless ``terminate=False``,
    as in evaluation: it then runs on, flagged unsafe); reaching ``horizon``
    truncates it. A non-finite or overflowing state counts as unsafe and is
    replaced by the previous state, so one blow-up never poisons a batch.

    Reset draws initial states uniformly from X0 with the env's own seeded
    generator, or takes them from the input's ``"state"`` with
    ``env.reset(td, set_state=True)``.

    Example:
        >>> from omegaconf import OmegaConf
        >>> system = OmegaConf.create({"name": "vdp", "dynamics": "cocktail.systems.oscillator.dynamics",
        ...     "state_names": ["s1", "s2"], "tau": 0.05, "horizon": 100, "disturbance": [0.0, 0.05],
        ...     "safe": {"low": [-2, -2], "high": [2, 2]}, "init": {"low": [-2, -2], "high": [2, 2]},
        ...     "control": {"low": [-20], "high": [20]}, "params": {}, "attack_scale": None})
        >>> plant = make_plant(system, batch_size=8, seed=0)
        >>> traj = plant.rollout(100, break_when_any_done=False)
        >>> traj["next", "safe"].shape
        torch.Size([8, 100, 1])
    """

    _supports_set_state = True
    batch_locked = True

    def __init__(
        self,
        cfg: SystemConfig,
        batch_size: int,
        reward: RewardConfig | None = None,
        seed: int | None = 0,
        device: str | torch.device = "cpu",
        noise_blocks: int = 1,
        terminate: bool = True,
    ):
        validate_system(cfg)
        super().__init__(batch_size=torch.Size([batch_size]), device=device)
        self.cfg = cfg
        # k > 1: the batch is k equal blocks of rows that see the same disturbance (common random numbers: the
        # evaluator simulates every attack setting of a controller in one batch, one block per setting)
        if noise_blocks < 1 or batch_size % noise_blocks:
            raise ValueError(f"noise_blocks={noise_blocks} must be >= 1 and divide the batch size {batch_size}")
        self.noise_blocks = int(noise_blocks)
        # False (evaluation plants): leaving X does not end the episode, so a rollout never resets mid-way (resets
        # were half of its cost); ``safe`` still records every step and the metrics stop at the first unsafe one
        self.terminate = bool(terminate)
        # a plain dataclass: reading an OmegaConf node at every step costs more than the step itself
        self.reward_cfg = RewardConfig(**OmegaConf.to_container(reward)) if isinstance(reward, DictConfig) else (
            reward if reward is not None else RewardConfig())
        self.substeps = int(getattr(cfg, "substeps", SystemConfig.substeps))
        # why no gradient flows and nothing is enclosed (a black box), or None for a torch plant
        self.black_box: str | None = None
        self._warned_non_finite = False
        if getattr(cfg, "ode", None) is not None:  # continuous time: RK4 simulates it, verification encloses the flow
            self.rhs: Callable[..., torch.Tensor] | None = get_method(cfg.ode)
            self.dynamics: Callable[..., torch.Tensor] = partial(rk4_step, self.rhs, substeps=self.substeps)
        elif getattr(cfg, "gym", None) is not None:
            self.rhs, self.dynamics = None, gym_step(cfg)
            self.black_box = f"{cfg.name} is a Gymnasium env ({cfg.gym.id}): a black box, no gradients or enclosures"
        else:
            self.rhs, self.dynamics = None, get_method(cfg.dynamics)
        observe = observation_map(cfg)
        self.maps_observation = observe is not None  # controllers read observe(state), not the state
        self.observe: Callable[[torch.Tensor], torch.Tensor] = observe if observe is not None else _same
        self.params = {k: float(v) for k, v in cfg.params.items()}
        self.tau = float(cfg.tau)
        self.horizon = int(cfg.horizon)
        self.state_dim = len(cfg.state_names)
        self.control_dim = len(cfg.control.low)
        # what controllers read: the state, or a Gymnasium plant's observation of it (system.observation)
        self.obs_dim = int(self.observe(torch.zeros(1, self.state_dim)).shape[-1])
        for name, values in [
            ("safe_low", cfg.safe.low),
            ("safe_high", cfg.safe.high),
            ("init_low", cfg.init.low),
            ("init_high", cfg.init.high),
            ("u_low", cfg.control.low),
            ("u_high", cfg.control.high),
            ("disturbance", cfg.disturbance),
            ("attack_scale", self._attack_scale(cfg)),
        ]:
            self.register_buffer(name, _tensor(values))
        halfspaces = list(getattr(cfg, "halfspaces", []))
        self.register_buffer("halfspace_a", _tensor([list(h.a) for h in halfspaces]).reshape(-1, self.state_dim))
        self.register_buffer("halfspace_b", _tensor([h.b for h in halfspaces]))
        self.u_scale = max(self.u_high.abs().max().item(), 1e-12)
        self._make_specs()
        self.set_seed(seed)

    @staticmethod
    def _attack_scale(cfg: SystemConfig) -> list[float]:
        if cfg.attack_scale is not None:
            return list(cfg.attack_scale)
        return [(hi - lo) / 2 for lo, hi in zip(cfg.safe.low, cfg.safe.high, strict=True)]

    def _make_specs(self) -> None:
        B, n, m = *self.batch_size, self.state_dim, self.control_dim
        u_spec = Bounded(low=self.u_low.expand(B, m), high=self.u_high.expand(B, m), shape=(B, m))
        self.observation_spec = Composite(
            observation=Unbounded((B, self.obs_dim)),
            state=Unbounded((B, n)),
            u=u_spec.clone(),
            safe=Categorical(2, shape=(B, 1), dtype=torch.bool),
            step_count=Unbounded((B, 1), dtype=torch.int64),
            shape=self.batch_size,
        )
        self.state_spec = Composite(
            state=Unbounded((B, n)),
            step_count=Unbounded((B, 1), dtype=torch.int64),
            shape=self.batch_size,
        )
        self.action_spec = u_spec
        self.reward_spec = Unbounded((B, 1))
        flag = Categorical(2, shape=(B, 1), dtype=torch.bool)
        self.done_spec = Composite(
            done=flag.clone(), terminated=flag.clone(), truncated=flag.clone(), shape=self.batch_size
        )

    # -- plant -------------------------------------------------------------

    @property
    def safe(self) -> Interval:
        """X's box (its half-spaces, if any, are :attr:`halfspace_a` and :attr:`halfspace_b`)."""
        return Interval(self.safe_low, self.safe_high)

    @property
    def init(self) -> Interval:
        """X0."""
        return Interval(self.init_low, self.init_high)

    def attack_box(self, eps, dtype: torch.dtype = torch.float32) -> torch.Tensor | None:
        """The observation attack of budget ``eps`` (a fraction of ``system.attack_scale``, or a sequence of them) as
        the per-dimension bound on ``|delta|``: shape ``[obs_dim]``, or ``[len(eps), obs_dim]``; None for no attack
        (``eps`` None)."""
        if eps is None:
            return None
        eps = torch.as_tensor(eps, dtype=dtype)
        return (eps if eps.dim() == 0 else eps.reshape(-1, 1)) * self.attack_scale.to(dtype)

    def in_safe_set(self, state: torch.Tensor) -> torch.Tensor:
        """Whether each state is inside X (its box and half-spaces), shape ``[..., 1]``."""
        inside = self.safe.contains(state)
        if not len(self.halfspace_b):
            return inside
        a, b = self.halfspace_a.to(state.dtype), self.halfspace_b.to(state.dtype)
        return inside & (state @ a.T <= b).all(-1, keepdim=True)

    def observation_box(self, samples: int = 4096) -> tuple[torch.Tensor, torch.Tensor]:
        """The box of what controllers read from X0: X0 itself, or the hull of the observations of seeded samples of
        X0 where ``system.observation`` maps states (what the sampled Lipschitz bound samples)."""
        if not self.maps_observation:
            return self.init_low, self.init_high
        obs = self.observe(self.init.sample(samples, torch.Generator().manual_seed(0)))
        return obs.min(0).values, obs.max(0).values

    def clip_control(self, u: torch.Tensor) -> torch.Tensor:
        return clip_box(u, self.u_low, self.u_high)

    def sample_disturbance(self, shape: torch.Size) -> torch.Tensor:
        k = self.noise_blocks
        w = 2 * torch.rand((shape[0] // k, *shape[1:], self.state_dim), generator=self.rng, device=self.device) - 1
        return (w if k == 1 else w.repeat(k, *[1] * (w.dim() - 1))) * self.disturbance

    def next_state(self, state: torch.Tensor, u: torch.Tensor, disturbance: torch.Tensor | None = None,
                   step=None) -> torch.Tensor:
        """One step of the plant from true states and applied controls; differentiable. A non-finite successor of a
        state inside X is the plant's error, named (:meth:`_non_finite`); ``step`` (per row or one) says when."""
        nxt = self.dynamics(state, u, self.tau, **self.params)
        if not bool(torch.isfinite(nxt).all()):
            self._non_finite(state, u, nxt, step)
        return nxt if disturbance is None else nxt + disturbance

    def _non_finite(self, state: torch.Tensor, u: torch.Tensor, nxt: torch.Tensor, step) -> None:
        """Name the first state inside X (below OVERFLOW, with a finite control) whose successor is NaN or inf: an
        error for a torch plant (its results would count the NaN as unsafe, and no proof can be sound for it), one
        warning for a black box. Outside X a trajectory has failed already: a diverged one's non-finite step is
        unsafe, as documented."""
        n = self.state_dim
        s, a, out = state.detach().reshape(-1, n), u.detach().reshape(-1, u.shape[-1]), nxt.detach().reshape(-1, n)
        asked = self.in_safe_set(s)[:, 0] & (s.abs() < OVERFLOW).all(-1) & torch.isfinite(a).all(-1)
        bad = ~torch.isfinite(out).all(-1) & asked
        if not bad.any() or (self.black_box is not None and self._warned_non_finite):
            return
        i = int(bad.nonzero()[0, 0])
        steps = None if step is None else torch.as_tensor(step).reshape(-1)
        when = "" if steps is None else f" at step {int(steps[i if len(steps) > 1 else 0])}"
        what = (f"system {self.cfg.name}: the plant returned {out[i].tolist()} from state {s[i].tolist()} (inside X) "
                f"and control {a[i].tolist()}{when}")
        if self.black_box is None:
            raise ConfigError(f"{what}; a plant must be finite on X x U")
        self._warned_non_finite = True
        log.warning("%s; such steps count as unsafe (said once)", what)

    def enclose_step(self, Z, u):
        """An affine form containing every disturbance-free successor of the states of ``Z`` under the controls of
        ``u`` (:mod:`cocktail.affine`): the dynamics on affine forms, or, for an ODE, its flow enclosure."""
        if self.black_box is not None:
            raise NotEnclosable(f"{self.black_box}: it cannot be evaluated on affine forms")
        if self.rhs is None:
            return self.dynamics(Z, u, self.tau, **self.params)
        return flow_enclosure(self.rhs, Z, u, self.tau, self.substeps, **self.params)

    def linearize(self, state: torch.Tensor | None = None, u: torch.Tensor | None = None):
        """Jacobians ``(A, B)`` of the disturbance-free step at ``(state, u)`` (default: the origin)."""
        state = torch.zeros(self.state_dim) if state is None else state
        u = torch.zeros(self.control_dim) if u is None else u
        if self.black_box is None:
            return torch.autograd.functional.jacobian(lambda s, a: self.next_state(s, a), (state, u))
        # a black box: central differences in float64, all 2 (n + m) perturbed points in one batched step
        x, h = torch.cat([state, u]).double(), 1e-6
        points = torch.cat([x + h * torch.eye(len(x)), x - h * torch.eye(len(x))])
        nxt = self.next_state(points[:, :self.state_dim], points[:, self.state_dim:])
        J = ((nxt[:len(x)] - nxt[len(x):]) / (2 * h)).T.float()
        return J[:, :self.state_dim], J[:, self.state_dim:]

    def reward_fn(self, next_state: torch.Tensor, u: torch.Tensor, safe: torch.Tensor) -> torch.Tensor:
        r = self.reward_cfg
        # |u|_1 / max|u_max|: the reported energy's own measure (sum_t |u(t)|_1) in units of the control bound, so
        # that with equal safety, less energy always means a higher return
        h = r.alive - r.control_weight * u.abs().sum(-1, keepdim=True) / self.u_scale
        if r.state_weight:
            # the distance to X's centre in X's half-widths, over its bounded dimensions (inf elsewhere: no term)
            X = self.safe
            h = h - r.state_weight * ((next_state - X.centre) / X.half).square().sum(-1, keepdim=True) / X.bounded.sum()
        return torch.where(safe, h, torch.full_like(h, r.punishment))

    # -- EnvBase -----------------------------------------------------------

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        state = tensordict[KEYS.state]
        u = self.clip_control(tensordict[KEYS.action])
        nxt = self.next_state(state, u, self.sample_disturbance(state.shape[:-1]), step=tensordict[KEYS.step_count])
        finite = (nxt.abs() < OVERFLOW).all(-1, keepdim=True)  # False for NaN and inf too
        if not finite.all():  # rare: a diverged trajectory keeps its (finite) last state; it is unsafe from here
            nxt = torch.where(finite, nxt, torch.nan_to_num(state, nan=0.0, posinf=OVERFLOW, neginf=-OVERFLOW))
        safe = finite & self.in_safe_set(nxt)
        step_count = tensordict[KEYS.step_count] + 1
        terminated = ~safe if self.terminate else torch.zeros_like(safe)
        truncated = ~terminated & (step_count >= self.horizon)
        return TensorDict(
            {
                KEYS.state: nxt,
                KEYS.observation: self.observe(nxt),  # attacks perturb a copy (never in place)
                KEYS.u: u,
                KEYS.safe: safe,
                KEYS.step_count: step_count,
                "reward": self.reward_fn(nxt, u, safe),
                "terminated": terminated,
                "truncated": truncated,
                "done": terminated | truncated,
            },
            batch_size=tensordict.batch_size,
        )

    def _reset(self, tensordict: TensorDictBase | None, **kwargs) -> TensorDictBase:
        if kwargs.get("set_state") and tensordict is not None and KEYS.state in tensordict.keys():
            state = tensordict[KEYS.state].to(self.init_low.dtype)
            if state.shape != (*self.batch_size, self.state_dim):
                raise ValueError(
                    f"initial states must have shape {(*self.batch_size, self.state_dim)}, got {tuple(state.shape)}"
                )
        else:
            state = self.init.sample(self.batch_size.numel(), self.rng)
        return TensorDict(
            {
                KEYS.state: state,
                KEYS.observation: self.observe(state.clone()),
                KEYS.u: torch.zeros((*self.batch_size, self.control_dim)),
                KEYS.safe: self.in_safe_set(state),
                KEYS.step_count: torch.zeros((*self.batch_size, 1), dtype=torch.int64),
            },
            batch_size=self.batch_size,
        )

    def _set_seed(self, seed: int | None) -> None:
        self.rng = torch.Generator(device=self.device)
        if seed is None:
            self.rng.seed()
        else:
            self.rng.manual_seed(int(seed))


def _same(state: torch.Tensor) -> torch.Tensor:
    return state


def make_plant(system: SystemConfig, reward: RewardConfig | None = None, batch_size: int = 1,
               seed: int | None = 0, noise_blocks: int = 1, terminate: bool = True) -> ControlSystem:
    """The one way to build a plant: ``system`` (``cfg.system``), ``reward`` (``cfg.reward``), a batch, a seed;
    evaluation plants add ``noise_blocks`` and ``terminate=False`` (see :class:`ControlSystem`)."""
    return ControlSystem(system, batch_size=batch_size, reward=reward, seed=seed, noise_blocks=noise_blocks,
                         terminate=terminate)
