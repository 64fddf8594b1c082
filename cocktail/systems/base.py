"""The batched plant: a TorchRL ``EnvBase`` carrying the plant's mathematics (:class:`PlantModel`).

The env is stateless in TorchRL's sense (like ``PendulumEnv``): the true state
travels in the tensordict under ``"state"``, and ``"observation"`` is what a
controller reads. Both are equal when the plant emits them; an attack transform
perturbs ``"observation"`` only, so the plant always evolves from the true state.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from cocktail.config import RewardConfig, SystemConfig
from cocktail.keys import KEYS
from cocktail.systems.plant import OVERFLOW, PlantModel


class ControlSystem(PlantModel, EnvBase):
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
        EnvBase.__init__(self, batch_size=torch.Size([batch_size]), device=device)
        # k > 1: the batch is k equal blocks of rows that see the same disturbance (common random numbers: the
        # evaluator simulates every attack setting of a controller in one batch, one block per setting)
        if noise_blocks < 1 or batch_size % noise_blocks:
            raise ValueError(f"noise_blocks={noise_blocks} must be >= 1 and divide the batch size {batch_size}")
        self.noise_blocks = int(noise_blocks)
        # False (evaluation plants): leaving X does not end the episode, so a rollout never resets mid-way (resets
        # were half of its cost); ``safe`` still records every step and the metrics stop at the first unsafe one
        self.terminate = bool(terminate)
        self._build(cfg, reward)
        self._make_specs()
        self.set_seed(seed)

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

    def sample_disturbance(self, shape: torch.Size) -> torch.Tensor:
        k = self.noise_blocks
        w = 2 * torch.rand((shape[0] // k, *shape[1:], self.state_dim), generator=self.rng, device=self.device) - 1
        return (w if k == 1 else w.repeat(k, *[1] * (w.dim() - 1))) * self.disturbance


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


def make_plant(system: SystemConfig, reward: RewardConfig | None = None, batch_size: int = 1,
               seed: int | None = 0, noise_blocks: int = 1, terminate: bool = True) -> ControlSystem:
    """The one way to build a plant: ``system`` (``cfg.system``), ``reward`` (``cfg.reward``), a batch, a seed;
    evaluation plants add ``noise_blocks`` and ``terminate=False`` (see :class:`ControlSystem`)."""
    return ControlSystem(system, batch_size=batch_size, reward=reward, seed=seed, noise_blocks=noise_blocks,
                         terminate=terminate)
