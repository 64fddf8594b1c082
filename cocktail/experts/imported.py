"""Experts trained elsewhere, as torch modules: ONNX files, Stable-Baselines3 zips and TorchRL actors.

Each maps observations ``[B, k]`` to controls ``[B, m]`` in physical units and is differentiable (attacks, A_W's
gradient training and the ONNX export of A_W and A_S go through it). A feed-forward one also has ``layers()``: the
float64 Linear / ReLU / Tanh list its Lipschitz bound and the verifiers read from its weights.

Why not onnx2torch for ONNX: it imports torchvision, whose wheels pin a torch build of their own; the feed-forward
graphs controllers are exported as convert exactly through :func:`cocktail.verify.readers.layers_from_onnx`, and any
other graph still runs, without gradients, in onnxruntime.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import torch
from torch import nn

from cocktail.io import ArtefactError
from cocktail.nets import BOUNDABLE, double_layer, linear_layer

log = logging.getLogger(__name__)


def _float32(layers: list[nn.Module]) -> nn.Sequential:
    return nn.Sequential(*[linear_layer(x.weight, x.bias).float() if isinstance(x, nn.Linear) else type(x)()
                           for x in layers])


def _boundable(modules: list[nn.Module]) -> list[nn.Module] | None:
    """``modules`` as float64 layers if every one is Linear or a boundable activation, else None."""
    if not modules or not all(isinstance(m, (nn.Linear, *BOUNDABLE)) for m in modules):
        return None
    return [double_layer(m) for m in modules]


def _scale_layer(low: torch.Tensor, high: torch.Tensor) -> nn.Linear:
    """``[-1, 1] -> [low, high]`` as a float64 Linear layer (a squashed actor's last step)."""
    return linear_layer(torch.diag((high - low).double() / 2), (high + low).double() / 2)


class OnnxNetwork(nn.Module):
    """A feed-forward ONNX controller converted to torch (its final clip dropped: the plant clips to U)."""

    differentiable = True

    def __init__(self, layers: list[nn.Module], path: Path):
        super().__init__()
        self.net, self._layers, self.path = _float32(layers), layers, path

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net(obs)

    def layers(self) -> list[nn.Module]:
        return self._layers


class OnnxRuntimeController(nn.Module):
    """Any other ONNX graph with input ``[B, k]`` and output ``[B, m]``, run in onnxruntime (no gradients: attacks
    use finite differences, and mixtures of it do not export)."""

    differentiable = False

    def __init__(self, path: Path):
        super().__init__()
        import onnxruntime

        try:
            self.session = onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])
        except Exception as e:
            raise ArtefactError(f"ONNX file {path} cannot be loaded: {e}") from e
        self.input_name = self.session.get_inputs()[0].name
        self.path = path

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        (out,) = self.session.run(None, {self.input_name: obs.detach().cpu().numpy().astype(np.float32)})
        return torch.from_numpy(out).to(obs.dtype).reshape(obs.shape[0], -1)


def onnx_expert(path: str | Path) -> nn.Module:
    """An ONNX file as a torch module where it is a feed-forward network, else in onnxruntime (the reason logged)."""
    from cocktail.verify.readers import layers_from_onnx

    path = Path(path)
    if not path.is_file():
        raise ArtefactError(f"ONNX file not found: {path}")
    try:
        return OnnxNetwork(layers_from_onnx(path), path)
    except ArtefactError as e:
        if "cannot be read" in str(e):
            raise
        log.info("expert %s: not a feed-forward network (%s); it runs in onnxruntime, without gradients", path, e)
        return OnnxRuntimeController(path)


class SB3Controller(nn.Module):
    """A Stable-Baselines3 policy's deterministic action, ``policy._predict(obs, deterministic=True)``, mapped to
    the action space as SB3's ``predict`` does (a squashed policy's ``[-1, 1]`` scaled to ``[low, high]``)."""

    differentiable = True

    def __init__(self, policy, path: Path):
        super().__init__()
        self.policy, self.path = policy.eval(), path
        space = policy.action_space
        self.register_buffer("low", torch.as_tensor(space.low, dtype=torch.float32))
        self.register_buffer("high", torch.as_tensor(space.high, dtype=torch.float32))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        a = self.policy._predict(obs.float(), deterministic=True).reshape(obs.shape[0], -1)
        return self.low + (a + 1) * (self.high - self.low) / 2 if self.policy.squash_output else a

    def layers(self) -> list[nn.Module]:
        """The actor's MLP (SAC, TD3, DDPG; PPO and A2C's policy net and action head) as float64 layers."""
        from stable_baselines3.common.torch_layers import FlattenExtractor

        p, actor = self.policy, getattr(self.policy, "actor", None)
        if hasattr(actor, "latent_pi") and not getattr(actor, "use_sde", False):  # SAC: tanh(mu(latent))
            modules, extractor = [*actor.latent_pi, actor.mu, nn.Tanh()], actor.features_extractor
        elif isinstance(getattr(actor, "mu", None), nn.Sequential):  # TD3, DDPG: mu ends in its tanh
            modules, extractor = list(actor.mu), actor.features_extractor
        elif hasattr(p, "mlp_extractor"):  # PPO, A2C
            modules, extractor = [*p.mlp_extractor.policy_net, p.action_net], p.pi_features_extractor
        else:
            modules, extractor = [], None
        layers = _boundable(modules) if isinstance(extractor, FlattenExtractor) else None
        if layers is None:
            raise TypeError(f"the SB3 policy {type(p).__name__} of {self.path} is not an MLP of Linear/ReLU/Tanh")
        return layers + [_scale_layer(self.low, self.high)] if p.squash_output else layers


def sb3_expert(path: str | Path, obs_dim: int, control_dim: int, trusted: bool = False) -> SB3Controller:
    """The policy of an SB3 ``.zip`` (any algorithm: the zip names its policy class), without its env; refused in
    one line if it is not an SB3 zip or its spaces do not fit the plant.

    The zip is read without unpickling (:func:`_sb3_plain`): its weights with ``weights_only=True``, its policy
    class, spaces and ``policy_kwargs`` from the plain fields of its ``data`` JSON. Only ``trusted`` lets
    Stable-Baselines3's own loader unpickle the ``:serialized:`` entries (code of the file's author runs then).
    """
    try:
        import gymnasium
        from stable_baselines3.common.save_util import load_from_zip_file
    except ImportError as e:
        raise ArtefactError("kind: sb3 experts need the gym extra: pip install -e '.[gym]'") from e

    path = Path(path)
    if not path.is_file():
        raise ArtefactError(f"Stable-Baselines3 file not found: {path}")
    try:
        data, params, _ = load_from_zip_file(path, device="cpu") if trusted else _sb3_plain(path)
    except ArtefactError:
        raise
    except Exception as e:
        raise ArtefactError(f"{path} is not a Stable-Baselines3 zip: {type(e).__name__}: {e}") from e
    if not data or "policy_class" not in data or "policy" not in (params or {}):
        raise ArtefactError(f"{path} is not a Stable-Baselines3 zip with a policy")
    obs, act = data["observation_space"], data["action_space"]
    if not isinstance(obs, gymnasium.spaces.Box) or obs.shape != (obs_dim,):
        raise ArtefactError(f"{path}: its policy observes {getattr(obs, 'shape', obs)}, the plant gives ({obs_dim},)")
    if not isinstance(act, gymnasium.spaces.Box) or act.shape != (control_dim,):
        raise ArtefactError(f"{path}: its policy acts in {act}, the plant takes {control_dim} continuous controls")
    policy = data["policy_class"](obs, act, lr_schedule=lambda _: 0.0, **data.get("policy_kwargs", {}))
    policy.load_state_dict(params["policy"])
    return SB3Controller(policy.to("cpu"), path)


def _sb3_plain(path: Path) -> tuple[dict, dict, None]:
    """What :func:`sb3_expert` needs of an SB3 zip, as ``load_from_zip_file`` returns it, read from plain fields
    only: the policy class named by its module and ``__init__`` (imported from ``stable_baselines3`` alone), the
    Box spaces from their ``dtype``, ``_shape``, ``low`` and ``high``, the weights as tensors. What only an unpickled
    entry could give is refused, naming the field and ``trusted``."""
    import importlib
    import io
    import json
    import re
    import zipfile

    import gymnasium
    from stable_baselines3.common.policies import BasePolicy

    def refuse(field: str, why: str):
        raise ArtefactError(f"{path}: its {field} {why}, which only unpickling could read; set the expert's "
                            "trusted=true if you trust this file (unpickling runs any code it holds)")

    with zipfile.ZipFile(path) as zf:
        names = set(zf.namelist())
        if "data" not in names or "policy.pth" not in names:
            raise ArtefactError(f"{path} is not a Stable-Baselines3 zip with a policy")
        data = json.loads(zf.read("data"))
        weights = torch.load(io.BytesIO(zf.read("policy.pth")), map_location="cpu", weights_only=True)
    cls = data.get("policy_class", {})
    name = re.match(r"<function (\w+)\.__init__ ", str(cls.get("__init__", "")))
    module = str(cls.get("__module__", ""))
    if name is None or not (module == "stable_baselines3" or module.startswith("stable_baselines3.")):
        refuse("policy_class", f"is not a Stable-Baselines3 policy ({module or 'no module'})")
    policy_class = getattr(importlib.import_module(module), name[1], None)
    if not (isinstance(policy_class, type) and issubclass(policy_class, BasePolicy)):
        refuse("policy_class", f"{module}.{name[1]} is not a policy class")

    def box(field: str):
        space = data.get(field, {})
        if "Box" not in str(space.get(":type:")) or not all(k in space for k in ("dtype", "_shape", "low", "high")):
            refuse(field, "is not a Box described in plain fields")
        shape = tuple(json.loads(space["_shape"]) if isinstance(space["_shape"], str) else space["_shape"])
        low, high = (np.array(str(space[k]).replace("[", " ").replace("]", " ").split(), dtype=space["dtype"])
                     .reshape(shape) for k in ("low", "high"))  # numpy's repr of the bounds, nested rows too
        return gymnasium.spaces.Box(low, high, shape, dtype=space["dtype"])

    kwargs = data.get("policy_kwargs", {})
    if ":serialized:" in kwargs:  # it held an object; an activation of torch.nn is named in its plain fields
        plain = {k: v for k, v in kwargs.items() if not k.startswith(":")}
        activation = re.fullmatch(r"<class 'torch\.nn\.modules\.activation\.(\w+)'>", str(plain.get("activation_fn")))
        if activation is None or any(isinstance(v, str) and v.startswith("<") for k, v in plain.items()
                                     if k != "activation_fn"):
            refuse("policy_kwargs", "hold Python objects")
        kwargs = {**plain, "activation_fn": getattr(nn, activation[1])}
    return {"policy_class": policy_class, "observation_space": box("observation_space"),
            "action_space": box("action_space"), "policy_kwargs": kwargs}, {"policy": weights}, None


class TorchRLController(nn.Module):
    """A TorchRL actor (a ``TensorDictModule``, e.g. a ``ProbabilisticActor``, saved whole with ``torch.save``),
    read deterministically: its one input key gets the observation, its ``action`` is the control."""

    differentiable = True

    def __init__(self, actor: nn.Module, path: Path):
        super().__init__()
        self.actor, self.path = actor.eval(), path
        self.in_key = actor.in_keys[0]

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        from tensordict import TensorDict
        from torchrl.envs.utils import ExplorationType, set_exploration_type

        with set_exploration_type(ExplorationType.DETERMINISTIC):
            out = self.actor(TensorDict({self.in_key: obs.float()}, batch_size=obs.shape[:1]))
        return out["action"].reshape(obs.shape[0], -1)

    def layers(self) -> list[nn.Module]:
        """A ``TensorDictModule`` around one MLP (TorchRL's ``MLP`` is an ``nn.Sequential``) as float64 layers."""
        inner = getattr(self.actor, "module", None)
        layers = _boundable(list(inner)) if isinstance(inner, nn.Sequential) else None
        if layers is None or self.actor.out_keys != ["action"]:
            raise TypeError(f"the TorchRL actor of {self.path} is not one MLP writing 'action'")
        return layers


def torchrl_expert(path: str | Path, trusted: bool = False) -> TorchRLController:
    """A TorchRL actor saved with ``torch.save(actor, path)``: unpickled (which runs any code the file holds), so
    only with ``trusted``, the user's word that the file is theirs to trust."""
    from tensordict.nn import TensorDictModuleBase

    path = Path(path)
    if not path.is_file():
        raise ArtefactError(f"TorchRL actor file not found: {path}")
    if not trusted:
        raise ArtefactError(f"{path}: a TorchRL actor is a pickle, and unpickling runs any code it holds; set the "
                            "expert's trusted=true if you trust this file, or export the actor to ONNX (kind: onnx)")
    try:
        actor = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as e:
        raise ArtefactError(f"{path} cannot be loaded as a TorchRL actor: {type(e).__name__}: {e}") from e
    if not isinstance(actor, TensorDictModuleBase) or len(actor.in_keys) != 1 or "action" not in actor.out_keys:
        raise ArtefactError(f"{path} holds {type(actor).__name__}, not a TorchRL actor with one input key and an "
                            "'action' output (save the actor module itself: torch.save(actor, path))")
    return TorchRLController(actor, path)
