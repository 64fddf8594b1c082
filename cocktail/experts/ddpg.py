"""Training neural experts with TorchRL's DDPG (``python -m cocktail.main stage=experts``)."""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path

import torch
from omegaconf import DictConfig, OmegaConf
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.modules import MLP, AdditiveGaussianModule, ValueOperator
from torchrl.objectives import DDPGLoss, SoftUpdate, ValueEstimators
from torchrl.record.loggers import Logger

from cocktail.checkpoint import Checkpoint, load_buffer, save_buffer, seeded
from cocktail.config import DDPGConfig, RewardConfig, SnapshotConfig
from cocktail.io import save_json
from cocktail.keys import KEYS
from cocktail.machine import machine
from cocktail.metrics import Scorer
from cocktail.nets import MLPController, MLPSpec
from cocktail.systems import ControlSystem
from cocktail.trainer import TrainLoop

log = logging.getLogger(__name__)
CHECKPOINT_KIND = "cocktail.ddpg_checkpoint.v2"  # v2: the TrainLoop's layout (selection, history, iteration)


def expert_reward(reward: DictConfig, train: DDPGConfig) -> RewardConfig:
    """The run's reward with this expert's overrides (experts differ by reward weights)."""
    base = OmegaConf.to_container(reward, resolve=True)
    return RewardConfig(**{**base, **train.reward})


def snapshot_score(snapshot: SnapshotConfig, validation: Scorer, partner: nn.Module | None = None
                   ) -> Callable[[nn.Module], dict]:
    """The score ``train_ddpg`` minimises over training snapshots (lexicographically): the distance of the validation
    S_r to ``snapshot.safe_rate`` beyond ``snapshot.tolerance``, the share of validation states both the snapshot
    and ``partner`` fail on (zero without a partner), the distance itself."""
    partner_unsafe = None if partner is None else ~validation.per_trajectory(partner)["safe"]

    def score(actor: nn.Module) -> dict:
        unsafe = ~validation.per_trajectory(actor)["safe"]
        safe_rate = 1.0 - unsafe.float().mean().item()
        shared = 0.0 if partner_unsafe is None else (unsafe & partner_unsafe).float().mean().item()
        distance = abs(safe_rate - snapshot.safe_rate)
        return {"score": [max(0.0, distance - snapshot.tolerance), shared, distance], "safe_rate": safe_rate,
                "shared_failures": shared}

    return score


def train_ddpg(
    name: str, plant: ControlSystem, train: DDPGConfig, logger: Logger | None = None, progress: bool = True,
    checkpoint: Path | None = None, score: Callable[[nn.Module], dict] | None = None,
) -> tuple[MLPController, dict]:
    """Train one DDPG actor on ``plant`` (batched over ``train.num_envs``, with the expert's reward); returns the
    actor and training statistics.

    With ``score`` (see :func:`snapshot_score`), the actor is scored every ``train.snapshot.every`` batches and the
    snapshot with the lowest score is returned instead of the last one. With ``checkpoint`` (a directory), the
    training state and the replay buffer are saved there every ``train.checkpoint_every`` batches, and a training
    interrupted after a save continues from it.
    """
    with seeded(train.seed):
        return _train_ddpg(name, plant, train, logger, progress, checkpoint, score)


def _ddpg_parts(plant: ControlSystem, train: DDPGConfig):
    """The actor (``u_max tanh``), the exploring policy (Gaussian noise annealed over the update batches), TorchRL's
    ``DDPGLoss`` with its target update, and one Adam per network."""
    n, m = plant.obs_dim, plant.control_dim
    actor_net = MLPController(
        MLPSpec(n, m, list(train.hidden), train.activation, output="tanh", out_scale=plant.u_high.tolist())
    )
    actor = TensorDictModule(actor_net, in_keys=[KEYS.observation], out_keys=[KEYS.action])
    critic = ValueOperator(
        MLP(in_features=n + m, out_features=1, num_cells=list(train.critic_hidden)),
        in_keys=[KEYS.observation, KEYS.action],
    )
    num_batches = max(1, (train.total_frames - train.init_random_frames) // train.frames_per_batch)
    noise = AdditiveGaussianModule(spec=plant.action_spec, sigma_init=1.0, sigma_end=0.1,
                                   annealing_num_steps=num_batches, std=(train.noise_sigma * plant.u_high).tolist())
    loss = DDPGLoss(actor, critic, loss_function="l2", delay_actor=True, delay_value=True)
    loss.make_value_estimator(ValueEstimators.TD0, gamma=train.gamma)
    opt_actor = torch.optim.Adam(loss.actor_network_params.values(True, True), lr=train.lr_actor)
    opt_critic = torch.optim.Adam(loss.value_network_params.values(True, True), lr=train.lr_critic)
    return actor_net, TensorDictSequential(actor, noise), noise, loss, SoftUpdate(loss, tau=train.target_update), \
        opt_actor, opt_critic


def _train_ddpg(name, plant, train, logger, progress, checkpoint, score):
    actor_net, explore, noise, loss, target, opt_actor, opt_critic = _ddpg_parts(plant, train)
    buffer = ReplayBuffer(storage=LazyTensorStorage(train.buffer_size), batch_size=train.batch_size)
    fpb = train.frames_per_batch
    best = None  # with a score: the best snapshot so far, with its weights
    # the buffer is a directory of its own, written before the state file, which marks the pair complete
    state_file = Checkpoint(checkpoint / "state.pt", CHECKPOINT_KIND) if checkpoint is not None else None

    def state() -> dict:
        save_buffer(buffer, checkpoint / "buffer.pt")
        return {"loss": loss.state_dict(), "opt_actor": opt_actor.state_dict(), "opt_critic": opt_critic.state_dict(),
                "sigma": noise.sigma.clone(), "best": best}

    def load(saved: dict) -> None:
        nonlocal buffer, best
        loss.load_state_dict(saved["loss"])
        opt_actor.load_state_dict(saved["opt_actor"])
        opt_critic.load_state_dict(saved["opt_critic"])
        noise.sigma.copy_(saved["sigma"])
        buffer, best = load_buffer(checkpoint / "buffer.pt", train.batch_size), saved["best"]

    loop = TrainLoop(f"DDPG {name}", -(-train.total_frames // fpb), train.snapshot.every, checkpoint=state_file,
                     state=state, load=load, generators={"plant": plant.rng}, logger=logger, progress=progress,
                     checkpoint_every=train.checkpoint_every, history_key="frames")
    resumed_from = loop.resume() * fpb
    collector = Collector(plant, explore, frames_per_batch=fpb,
                          total_frames=max(fpb, train.total_frames - resumed_from),
                          init_random_frames=max(0, train.init_random_frames - resumed_from),
                          auto_register_policy_transforms=False)  # the policy is state-feedback: no InitTracker
    batches = iter(collector)

    def step(it: int) -> None:
        data = next(batches)
        buffer.extend(data.reshape(-1))
        if (it + 1) * fpb < train.init_random_frames:  # random actions only fill the buffer
            return
        for _ in range(train.updates_per_batch):
            losses = loss(buffer.sample())
            opt_critic.zero_grad()
            opt_actor.zero_grad()
            # DDPGLoss detaches the critic inside the actor loss, so one backward serves both.
            (losses["loss_value"] + losses["loss_actor"]).backward()
            opt_critic.step()
            opt_actor.step()
            target.step()
        noise.step()
        frames = (it + 1) * fpb
        loop.held.log_scalar(f"experts/{name}/reward", data["next", "reward"].mean().item(), step=frames)
        for key in ("loss_actor", "loss_value"):
            loop.held.log_scalar(f"experts/{name}/{key}", losses[key].item(), step=frames)
        collector.update_policy_weights_()

    def evaluate(iteration: int) -> None:
        nonlocal best
        frames = iteration * fpb
        if score is None or frames < train.init_random_frames:
            return
        scored = {"frames": frames, **score(actor_net)}
        loop.history.append(scored)
        for key in ("safe_rate", "shared_failures"):
            loop.held.log_scalar(f"experts/{name}/snapshot_{key}", scored[key], step=frames)
        if best is None or scored["score"] < best["score"]:
            best = {**scored, "actor": {k: v.clone() for k, v in actor_net.state_dict().items()}}

    wall = loop.run(step, evaluate)
    collector.shutdown()
    stats = {"frames": loop.iterations * fpb, "wall_time_s": wall, "seconds": loop.seconds,
             "resumed_from_frame": resumed_from}
    if best is not None:
        actor_net.load_state_dict(best.pop("actor"))
        stats["snapshot"] = best  # which snapshot was kept, at what validation S_r
        stats["scored_snapshots"] = loop.history
    return actor_net.eval(), stats


def train_card(name: str, cfg: DictConfig, train: DDPGConfig, metrics: dict, stats: dict, actor: MLPController) -> dict:
    """The JSON card stored next to a trained expert's checkpoint (``cfg`` is the run's root config: a card records
    the system, the reward and the validation set)."""
    return {
        "name": name,
        "system": cfg.system.name,
        "kind": "mlp",
        "trained_with": "torchrl DDPG (cocktail.experts.ddpg)",
        "architecture": asdict(actor.spec),
        "train": OmegaConf.to_container(train, resolve=True),
        "reward": asdict(expert_reward(cfg.reward, train)),
        "seed": train.seed,
        # measured on the validation states (the reported evaluation set is the evaluate stage's alone)
        "evaluation": {"num_initial_states": cfg.eval.num_validation_states, "seed": cfg.eval.validation_seed,
                       **metrics},
        "training": stats,
        "machine": machine(),
        "reproduce": f"python -m cocktail.main system={cfg.system.name} stage=experts expert=[{name}]",
    }


def save_expert(actor: MLPController, card: dict, directory: Path) -> Path:
    path = actor.save(directory / f"{card['name']}.pt", card=card)
    save_json(card, directory / f"{card['name']}.json")
    return path
