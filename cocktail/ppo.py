"""Learning the mixing policy (A_W) or the switching policy (A_S) with TorchRL's PPO.

The loop follows TorchRL's ``sota-implementations/ppo``: a ``Collector`` over the batched, transformed plant,
``GAE`` advantages, several epochs of minibatches from a ``ReplayBuffer`` per batch, ``KLPENPPOLoss`` (the
paper's objective, ratio * advantage - beta * KL) or ``ClipPPOLoss``.
"""

from __future__ import annotations

import copy
import logging
import math
from pathlib import Path
from typing import Callable

import torch
from omegaconf import DictConfig, OmegaConf
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.data.replay_buffers.samplers import SamplerWithoutReplacement
from torchrl.envs import TransformedEnv
from torchrl.modules import MLP, OneHotCategorical, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import ClipPPOLoss, KLPENPPOLoss
from torchrl.objectives.value import GAE
from torchrl.record.loggers import Logger

from cocktail.checkpoint import Checkpoint, seeded
from cocktail.io import ArtefactError, load_torch, save_torch
from cocktail.keys import KEYS
from cocktail.mixing import MixedController, MixingTransform
from cocktail.nets import ACTIVATIONS
from cocktail.registry import Registry
from cocktail.systems import ControlSystem
from cocktail.trainer import TrainLoop

log = logging.getLogger(__name__)
POLICY_KIND = "cocktail.mixing_policy"  # A_W or A_S as PPO (or a selection among its candidates) made it
GRADIENT_POLICY_KIND = "cocktail.mixing_policy_gradient"  # A_W∇: the same network, trained through the closed loop
CHECKPOINT_KIND = "cocktail.ppo_checkpoint"
Selector = Callable[[nn.Module], dict]  # a controller -> its metrics on the validation states

LOSSES = Registry("PPO loss")
LOSSES.register("klpen", lambda actor, critic, train, **common: KLPENPPOLoss(
    actor, critic, beta=train.beta, dtarg=train.kl_target, **common), label="KL-penalised PPO",
    doc="the paper's objective: ratio * A - beta * KL, beta adapted toward kl_target")
LOSSES.register("clip", lambda actor, critic, train, **common: ClipPPOLoss(
    actor, critic, clip_epsilon=train.clip_epsilon, **common), label="PPO-clip", doc="PPO's clipped surrogate")


def make_weights_net(n_obs: int, n_experts: int, mode: str, train: DictConfig,
                     init_weights: list[float] | None = None, constant: bool = False) -> nn.Module:
    """The policy network: observations to TanhNormal parameters (A_W) or logits (A_S).

    Every state starts at the same action: the weights ``init_weights`` (default ``train.init_weight`` for every
    expert), or a uniform choice. ``constant=True`` zeroes the last layer's weights, so the deterministic policy is
    exactly that weight vector everywhere (a single expert is the one-hot vector: a special case of the mixture).
    """
    out = 2 * n_experts if mode == "weights" else n_experts
    net = MLP(in_features=n_obs, out_features=out, num_cells=list(train.hidden),
              activation_class=ACTIVATIONS[train.activation])
    last = net[-1]
    weights = [train.init_weight] * n_experts if init_weights is None else list(init_weights)
    with torch.no_grad():
        last.weight.mul_(0.0 if constant else 0.01)
        last.bias.zero_()
        if mode == "weights":
            last.bias[:n_experts] = torch.tensor([math.atanh(w / train.bound) for w in weights])
    return net


def single_expert_policy(index: int, n_obs: int, n_experts: int, train: DictConfig) -> nn.Module:
    """The weights net of "expert ``index`` alone": weight 1 on it, 0 on the others, in every state."""
    return make_weights_net(n_obs, n_experts, "weights", train,
                            [1.0 if i == index else 0.0 for i in range(n_experts)], constant=True)


def make_actor(weights_net: nn.Module, env, mode: str, train: DictConfig) -> ProbabilisticActor:
    if mode == "weights":
        module = TensorDictModule(
            nn.Sequential(weights_net, NormalParamExtractor(scale_mapping=f"biased_softplus_{train.init_std}")),
            in_keys=[KEYS.observation], out_keys=["loc", "scale"],
        )
        return ProbabilisticActor(
            module, in_keys=["loc", "scale"], spec=env.action_spec, distribution_class=TanhNormal,
            distribution_kwargs={"low": -train.bound, "high": train.bound}, return_log_prob=True,
        )
    module = TensorDictModule(weights_net, in_keys=[KEYS.observation], out_keys=["logits"])
    return ProbabilisticActor(
        module, in_keys=["logits"], spec=env.action_spec, distribution_class=OneHotCategorical, return_log_prob=True
    )


def make_loss(actor, critic, train: DictConfig):
    return LOSSES[train.loss].entry(actor, critic, train, entropy_coeff=train.entropy_coeff,
                                    critic_coeff=train.critic_coeff, loss_critic_type="l2", normalize_advantage=True)


def train_policy(
    plant: ControlSystem, experts: nn.ModuleDict, mode: str, train: DictConfig, out_dir: Path, select: Selector,
    seed: int = 0, logger: Logger | None = None, progress: bool = True, resume: bool = True,
    init_weights: list[float] | None = None,
) -> tuple[MixedController, dict]:
    """Train the mixing (``mode="weights"``) or switching (``mode="switch"``) policy on ``plant`` (batched over the
    parallel environments); keep the iterate that ``select`` (metrics on validation states) ranks best.

    ``init_weights`` warm-starts A_W at a fixed weight vector (e.g. the best single expert's one-hot vector).
    With ``resume``, a checkpoint left in ``out_dir`` by an interrupted run is continued; otherwise it is ignored.
    """
    with seeded(seed):
        return _train_policy(plant, experts, mode, train, out_dir, select, logger, progress, resume, init_weights)


def _log_weights(loop: TrainLoop, controller: MixedController, select, experts: list[str], tag: str, at: int) -> None:
    """The mean weight of each expert over the validation states, as distillation and evaluation see them."""
    if hasattr(select, "states"):
        with torch.no_grad():
            mean = controller.weights(select.plant.observe(select.states)).mean(0)
        for name, w in zip(experts, mean.tolist(), strict=True):
            loop.held.log_scalar(f"{tag}/validation/weight/{name}", w, step=at)


def _train_policy(plant, experts, mode, train, out_dir, select, logger, progress, resume, init_weights):
    tag = "mix" if mode == "weights" else "switch"
    env = TransformedEnv(plant, MixingTransform(experts, plant.u_low, plant.u_high, mode, train.bound))
    weights_net = make_weights_net(plant.obs_dim, len(experts), mode, train, init_weights)
    actor = make_actor(weights_net, env, mode, train)
    critic = ValueOperator(
        MLP(in_features=plant.obs_dim, out_features=1, num_cells=list(train.hidden),
            activation_class=ACTIVATIONS[train.activation]),
        in_keys=[KEYS.observation],
    )
    advantage = GAE(gamma=train.gamma, lmbda=train.lmbda, value_network=critic, average_gae=False)
    loss = make_loss(actor, critic, train)
    optim = torch.optim.Adam(loss.parameters(), lr=train.lr)
    iterations = max(1, train.total_frames // train.frames_per_batch)
    end_factor = 0.1 if train.lr_schedule == "linear" else 1.0
    scheduler = torch.optim.lr_scheduler.LinearLR(optim, 1.0, end_factor, total_iters=iterations)
    buffer = ReplayBuffer(
        storage=LazyTensorStorage(train.frames_per_batch), sampler=SamplerWithoutReplacement(),
        batch_size=train.minibatch_size,
    )
    controller = MixedController(weights_net, experts, mode, train.bound, plant.u_low, plant.u_high)
    loop = TrainLoop(tag, iterations, train.eval_every,
                     checkpoint=Checkpoint(out_dir / "checkpoint.pt", CHECKPOINT_KIND),
                     state=lambda: {"loss": loss.state_dict(), "optim": optim.state_dict(),
                                    "scheduler": scheduler.state_dict()},
                     load=lambda saved: (loss.load_state_dict(saved["loss"]), optim.load_state_dict(saved["optim"]),
                                         scheduler.load_state_dict(saved["scheduler"])),
                     generators={"plant": plant.rng}, logger=logger, progress=progress, history_key="frames",
                     patience=train.patience)
    done_iterations = loop.resume() if resume else 0  # a run killed mid-training resumes from its last checkpoint
    collector = Collector(env, actor, frames_per_batch=train.frames_per_batch,
                          total_frames=max(1, iterations - done_iterations) * train.frames_per_batch,
                          auto_register_policy_transforms=False)
    batches = iter(collector)

    def evaluate(iteration: int) -> None:
        frames = iteration * train.frames_per_batch
        metrics = select(controller)
        _log_weights(loop, controller, select, list(experts), tag, frames)
        if loop.offer(f"frames {frames}", frames, metrics, {k: v.clone() for k, v in weights_net.state_dict().items()}):
            _, chosen, state = loop.selection.chosen  # not always this iterate: an earlier one may be chosen again
            net = copy.deepcopy(weights_net)
            net.load_state_dict(state)
            save_policy(net, mode, train, list(experts), out_dir / "best.pt", chosen)

    def step(it: int) -> None:
        data = next(batches)
        with torch.no_grad():
            advantage(data)
        buffer.extend(data.reshape(-1))
        for _ in range(train.epochs):
            for _ in range(train.frames_per_batch // train.minibatch_size):
                losses = loss(buffer.sample())
                total = sum(v for k, v in losses.items() if k.startswith("loss_"))
                optim.zero_grad()
                total.backward()
                nn.utils.clip_grad_norm_(loss.parameters(), train.max_grad_norm)
                optim.step()
        scheduler.step()
        collector.update_policy_weights_()
        frames = (it + 1) * train.frames_per_batch
        loop.held.log_scalar(f"{tag}/reward", data["next", "reward"].mean().item(), step=frames)
        for k, v in losses.items():
            if v.numel() == 1:
                loop.held.log_scalar(f"{tag}/{k}", v.item(), step=frames)
        for i, name in enumerate(experts):
            loop.held.log_scalar(f"{tag}/weight/{name}", data[KEYS.action][..., i].float().mean().item(), step=frames)
        loop.held.log_scalar(f"{tag}/lr", scheduler.get_last_lr()[0], step=frames)

    if done_iterations == 0:
        evaluate(0)  # the initial policy is a candidate too (every weight init_weight, or a uniform choice)
    seconds = loop.run(step, evaluate)
    collector.shutdown()
    selected, best, best_state = loop.selection.chosen
    weights_net.load_state_dict(best_state)
    stats = {"wall_time_s": seconds, "frames": (loop.stopped_at or iterations) * train.frames_per_batch,
             "best": best, "iterate": selected, "history": loop.history, "resumed_from_iteration": done_iterations,
             "stopped_at": loop.stopped_at, "seconds": loop.seconds}
    return controller.eval(), stats


def save_policy(weights_net: nn.Module, mode: str, train: DictConfig, expert_names: list[str], path: Path,
                metrics: dict | None = None, gradient: DictConfig | None = None) -> Path:
    """A mixing policy: ``train`` is the PPO section its network was built (and, without ``gradient``, trained)
    with; with ``gradient`` (``mix_gradient``) it is A_W∇, its own kind, recording the settings that trained it."""
    return save_torch({
        "kind": POLICY_KIND if gradient is None else GRADIENT_POLICY_KIND, "mode": mode, "experts": expert_names,
        "state_dict": weights_net.state_dict(), "train": OmegaConf.to_container(train, resolve=True),
        "metrics": metrics, **({} if gradient is None else {"gradient": OmegaConf.to_container(gradient, resolve=True)}),
    }, path)


def load_policy(path: Path, experts: nn.ModuleDict, plant: ControlSystem) -> MixedController:
    """Rebuild A_W, A_W∇ or A_S from ``save_policy``'s checkpoint around the given experts."""
    ckpt = load_torch(path)
    if ckpt.get("kind") not in (POLICY_KIND, GRADIENT_POLICY_KIND):
        raise ArtefactError(f"checkpoint {path} is not a mixing policy (found {ckpt.get('kind')!r})")
    if ckpt["experts"] != list(experts):
        raise ValueError(f"{path} was trained with experts {ckpt['experts']}, but the run selects {list(experts)}")
    train = OmegaConf.create(ckpt["train"])
    net = make_weights_net(plant.obs_dim, len(experts), ckpt["mode"], train)
    net.load_state_dict(ckpt["state_dict"])
    return MixedController(net, experts, ckpt["mode"], train.bound, plant.u_low, plant.u_high).eval()
