"""Adaptive mixing (A_W) and the switching baseline (A_S): a TorchRL transform and the controllers it defines.

The policy's action is a weight vector ``a`` over the experts. :class:`MixingTransform` writes the experts'
controls for the current observation into the tensordict (``"expert_u"``, ``[B, n_experts, m]``) and, before the
plant steps, turns ``a`` into ``u = clip(sum_i a_i * expert_i(observation), U)``. With ``mode="weights"`` the
weights are bounded, ``a in [-A_B, A_B]^n`` (A_W); with ``mode="switch"`` the action is one-hot, so ``u`` is exactly
one expert's control (A_S, Wang et al. ICCAD 2020).
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.data import Bounded, Composite, OneHot, Unbounded
from torchrl.envs.transforms import Transform

from cocktail.keys import KEYS, Keys
from cocktail.systems import clip_box

MODES = ("weights", "switch")


def expert_controls(experts: nn.ModuleDict, observation: torch.Tensor) -> torch.Tensor:
    """Every expert's control for ``observation``: ``[..., n_experts, m]``."""
    return torch.stack([expert(observation) for expert in experts.values()], dim=-2)


def blend(weights: torch.Tensor, controls: torch.Tensor) -> torch.Tensor:
    """``sum_i a_i * kappa_i(s)``: Eq. (5) before its clip."""
    return (weights.unsqueeze(-1) * controls).sum(-2)


def mix(weights: torch.Tensor, controls: torch.Tensor, low: torch.Tensor, high: torch.Tensor) -> torch.Tensor:
    """The paper's Eq. (5): ``clip(sum_i a_i * kappa_i(s), U_inf, U_sup)``."""
    return clip_box(blend(weights, controls), low, high)


class MixingTransform(Transform):
    """Wraps experts around a plant; the policy's action becomes the weights of the experts.

    Args:
        experts: the expert modules, states ``[B, n]`` to controls ``[B, m]``.
        u_low, u_high: the control bound U that the mixture is clipped to.
        mode: ``"weights"`` (bounded weights, A_W) or ``"switch"`` (one-hot choice, A_S).
        bound: A_B, the bound on each weight in ``"weights"`` mode.
        keys: the tensordict keys read and written (``observation``, ``expert_u``, ``action``).

    Example:
        >>> import torch
        >>> from omegaconf import OmegaConf
        >>> from torch import nn
        >>> from torchrl.envs import TransformedEnv
        >>> from cocktail.experts import LinearController
        >>> from cocktail.systems import make_plant
        >>> plant = make_plant(OmegaConf.create({"name": "vdp", "dynamics": "cocktail.systems.oscillator.dynamics",
        ...     "state_names": ["s1", "s2"], "tau": 0.05, "horizon": 100, "disturbance": [0.0, 0.0],
        ...     "safe": {"low": [-2, -2], "high": [2, 2]}, "init": {"low": [-2, -2], "high": [2, 2]},
        ...     "control": {"low": [-20], "high": [20]}, "params": {}, "attack_scale": None}), batch_size=8)
        >>> experts = nn.ModuleDict({"a": LinearController(torch.tensor([[1.0, 1.0]])),
        ...                          "b": LinearController(torch.tensor([[0.0, 2.0]]))})
        >>> env = TransformedEnv(plant, MixingTransform(experts, plant.u_low, plant.u_high))
        >>> env.action_spec.shape  # one weight per expert
        torch.Size([8, 2])
        >>> env.rollout(5, break_when_any_done=False)["next", "u"].shape
        torch.Size([8, 5, 1])
    """

    def __init__(self, experts: nn.ModuleDict, u_low: torch.Tensor, u_high: torch.Tensor, mode: str = "weights",
                 bound: float = 2.0, keys: Keys = KEYS):
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        if mode == "weights" and not bound > 0:
            raise ValueError(f"the weight bound A_B must be > 0, got {bound}")
        super().__init__(in_keys=[keys.observation], out_keys=[keys.expert_u], in_keys_inv=[keys.action])
        self.experts = experts
        self.mode = mode
        self.bound = float(bound)
        self.keys = keys
        self.register_buffer("u_low", torch.as_tensor(u_low, dtype=torch.float32).clone())
        self.register_buffer("u_high", torch.as_tensor(u_high, dtype=torch.float32).clone())

    @property
    def num_experts(self) -> int:
        return len(self.experts)

    def _write_expert_controls(self, td: TensorDictBase) -> TensorDictBase:
        with torch.no_grad():  # the experts are fixed; PPO only learns the weights
            return td.set(self.keys.expert_u, expert_controls(self.experts, td[self.keys.observation]))

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._write_expert_controls(next_tensordict)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._write_expert_controls(tensordict_reset)

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        k = self.keys
        u = mix(tensordict[k.action].to(torch.float32), tensordict[k.expert_u], self.u_low, self.u_high)
        return tensordict.set(k.action, u)

    def transform_action_spec(self, action_spec):
        # Called with the full action Composite: replace its "action" leaf by the weights' spec.
        leaf = action_spec[self.keys.action] if isinstance(action_spec, Composite) else action_spec
        shape = (*leaf.shape[:-1], self.num_experts)
        if self.mode == "switch":
            weights = OneHot(self.num_experts, shape=shape, dtype=torch.int64)
        else:
            weights = Bounded(low=-self.bound, high=self.bound, shape=shape)
        if not isinstance(action_spec, Composite):
            return weights
        action_spec = action_spec.clone()
        action_spec[self.keys.action] = weights
        return action_spec

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        m = self.u_high.shape[-1]
        observation_spec[self.keys.expert_u] = Unbounded((*observation_spec.shape, self.num_experts, m))
        return observation_spec


class MixedController(nn.Module):
    """A_W or A_S as one state-feedback controller: ``u = clip(sum_i a_i(s) kappa_i(s), U)``.

    ``weights_net`` maps observations to the deterministic action: the TanhNormal's location squashed to
    ``A_B * tanh(loc)`` for A_W, the arg-max one-hot for A_S. This is the controller that evaluation, attacks
    and distillation use, so all of them see the same deterministic policy.
    """

    mixture = True  # not a single network: no Lipschitz product, not verifiable by CROWN

    def __init__(self, weights_net: nn.Module, experts: nn.ModuleDict, mode: str, bound: float, u_low, u_high):
        super().__init__()
        self.weights_net, self.experts, self.mode, self.bound = weights_net, experts, mode, float(bound)
        self.register_buffer("u_low", torch.as_tensor(u_low, dtype=torch.float32))
        self.register_buffer("u_high", torch.as_tensor(u_high, dtype=torch.float32))
        self.differentiable = all(getattr(e, "differentiable", True) for e in experts.values())

    def weights(self, state: torch.Tensor) -> torch.Tensor:
        out = self.weights_net(state)
        if self.mode == "switch":
            return nn.functional.one_hot(out.argmax(-1), out.shape[-1]).to(state.dtype)
        loc = out[..., : out.shape[-1] // 2]
        return self.bound * torch.tanh(loc)

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        return mix(self.weights(state), expert_controls(self.experts, state), self.u_low, self.u_high)

    def unclipped(self, state: torch.Tensor) -> torch.Tensor:
        """The mixture before its clip to U, as the other controllers' outputs are (the plant clips those): what an
        attack on the output differentiates, so that a saturated mixture does not hide its gradient."""
        return blend(self.weights(state), expert_controls(self.experts, state))
