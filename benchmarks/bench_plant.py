"""Plant stepping throughput: the TorchRL env rollout against a plain torch loop doing the same arithmetic.

    python benchmarks/bench_plant.py            # writes benchmarks/results/plant.json and prints a table

Both loops apply the same controller (a fixed linear feedback), clip to U, step the same dynamics function and
draw the same disturbance; the env path adds TorchRL's tensordict plumbing (specs, done handling, step_mdp). The
controller fails most trajectories, so the training plant (leaving X terminates) resets at almost every step; the
evaluation plant (``terminate=False``) never resets, like the plain loop.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir
from tensordict import TensorDict

from cocktail.config import register
from cocktail.experts import LinearController
from cocktail.machine import machine
from cocktail.metrics import as_policy
from cocktail.systems import ControlSystem, sample_box

ROOT = Path(__file__).resolve().parents[1]


def plant(system: str, batch: int, terminate: bool = True) -> ControlSystem:
    register()
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = compose(config_name="config", overrides=[f"system={system}"])
    return ControlSystem(cfg.system, batch_size=batch, reward=cfg.reward, seed=0, terminate=terminate)


def torchrl_rollout(env: ControlSystem, controller, s0: torch.Tensor, steps: int) -> float:
    td = env.reset(TensorDict({"state": s0}, batch_size=env.batch_size), set_state=True)
    start = time.perf_counter()
    with torch.no_grad():
        env.rollout(steps, as_policy(controller), tensordict=td, auto_reset=False, break_when_any_done=False)
    return time.perf_counter() - start


def plain_loop(env: ControlSystem, controller, s0: torch.Tensor, steps: int) -> float:
    s = s0.clone()
    start = time.perf_counter()
    with torch.no_grad():
        for _ in range(steps):
            u = env.clip_control(controller(s))
            s = env.dynamics(s, u, env.tau, **env.params) + env.sample_disturbance(s.shape[:-1])
            safe = env.in_safe_set(s)
            reward = env.reward_fn(s, u, safe)  # noqa: F841  (the env computes it too)
    return time.perf_counter() - start


def main(repeats: int = 5) -> None:
    torch.set_num_threads(1)
    rows = []
    for system in ("oscillator", "threed", "cartpole"):
        for batch in (500, 4096):
            env, evaluation = plant(system, batch), plant(system, batch, terminate=False)
            s0 = sample_box(env.init_low, env.init_high * 0.1, batch, torch.Generator().manual_seed(0))
            controller = LinearController(torch.ones(1, env.state_dim))
            steps = env.horizon
            # interleaved, best of `repeats`: the machine's speed drifts between runs a minute apart
            t_env, t_eval, t_plain = (min(ts) for ts in zip(*[
                (torchrl_rollout(env, controller, s0, steps), torchrl_rollout(evaluation, controller, s0, steps),
                 plain_loop(env, controller, s0, steps)) for _ in range(repeats)]))
            rows.append({"system": system, "batch": batch, "steps": steps,
                         "torchrl_transitions_per_s": batch * steps / t_env,
                         "evaluation_transitions_per_s": batch * steps / t_eval,
                         "plain_transitions_per_s": batch * steps / t_plain, "ratio_time": t_env / t_plain,
                         "ratio_time_evaluation": t_eval / t_plain})
            print(f"{system:10s} B={batch:5d}  torchrl {rows[-1]['torchrl_transitions_per_s']:>12,.0f}/s  "
                  f"(evaluation plant {rows[-1]['evaluation_transitions_per_s']:>12,.0f}/s)  "
                  f"plain {rows[-1]['plain_transitions_per_s']:>12,.0f}/s  time ratio {rows[-1]['ratio_time']:.2f} "
                  f"(evaluation {rows[-1]['ratio_time_evaluation']:.2f})")
    out = ROOT / "benchmarks" / "results" / "plant.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"rows": rows, "machine": machine(), "command": " ".join(sys.argv)}, indent=2) + "\n")


if __name__ == "__main__":
    main()
