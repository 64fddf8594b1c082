"""Train a Stable-Baselines3 expert on a Gymnasium plant's own env, as a user of SB3 would: its own reward, its own
reset distribution, nothing of Cocktail's. The zoo's ``sb3_*.zip`` experts were made by this script.

    python benchmarks/train_sb3_expert.py system=inverted_pendulum --steps 20000 --seed 0
    python benchmarks/train_sb3_expert.py system=gym_pendulum --steps 20000 --seed 0
    python benchmarks/train_sb3_expert.py system=inverted_double_pendulum --algo td3 --steps 100000 --seed 0

Writes ``cocktail/zoo/<system>/sb3_<algo>.zip`` (or ``--out``) and its card ``.json`` beside it, in the zoo's format
(docs/experts.md): the budget, the seed, the machine, the wall time, the env's own mean episode return over 10
episodes, and the expert's S_r, energy and L on the system's evaluation states as Cocktail measures them (which
``tests/test_experts.py`` reproduces).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import gymnasium
import torch
from stable_baselines3 import SAC, TD3
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.monitor import Monitor

from cocktail.config import ZOO, register
from cocktail.experts import build_expert
from cocktail.io import save_json
from cocktail.machine import machine
from cocktail.metrics import Scorer
from cocktail.systems import evaluation_states, make_plant
from cocktail.verify.lipschitz import controller_spectral_product

ALGORITHMS = {"sac": SAC, "td3": TD3}


def make_cfg(*overrides: str):
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=str(Path(__file__).resolve().parents[1] / "conf"), version_base="1.3"):
        return compose(config_name="config", overrides=list(overrides))


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("system", help="system=<name>: a Gymnasium plant of conf/system")
    p.add_argument("--algo", choices=sorted(ALGORITHMS), default="sac")
    p.add_argument("--steps", type=int, default=20_000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--hidden", type=int, nargs="+", default=[64, 64])
    p.add_argument("--out", type=Path, default=None)
    args = p.parse_args(argv)
    name = args.system.removeprefix("system=")
    expert = f"sb3_{args.algo}"
    torch.set_num_threads(1)
    register()
    gym = make_cfg(f"system={name}").system.get("gym")
    if gym is None or ":" in gym.id:
        sys.exit(f"train_sb3_expert: system {name!r} is not a registered Gymnasium env")
    env_id = gym.id
    out = args.out or ZOO / name / f"{expert}.zip"
    env = gymnasium.make(env_id, **gym.get("kwargs", {}))
    model = ALGORITHMS[args.algo]("MlpPolicy", env, seed=args.seed, verbose=0,
                                  policy_kwargs={"net_arch": list(args.hidden)})
    model.set_logger(Logger(folder=None, output_formats=[]))  # SB3's default makes an empty /tmp/SB3-<time> per run
    start = time.perf_counter()
    model.learn(total_timesteps=args.steps)
    wall = time.perf_counter() - start
    mean, std = evaluate_policy(model, Monitor(gymnasium.make(env_id, **gym.get("kwargs", {}))), n_eval_episodes=10,
                                deterministic=True)
    out.parent.mkdir(parents=True, exist_ok=True)
    model.save(out)
    cfg = make_cfg(f"system={name}", f"expert=[{expert}]", f"expert.{expert}.path={out}")
    plant = make_plant(cfg.system, cfg.reward)
    controller = build_expert(expert, cfg.expert[expert], plant)
    metrics = Scorer(cfg.system, cfg.reward, evaluation_states(plant, cfg.eval), seed=0)(controller)
    card = {"name": expert, "system": name, "kind": "sb3",
            "trained_with": f"stable-baselines3 {args.algo.upper()} on {env_id} (its own reward and resets)",
            "architecture": {"net_arch": list(args.hidden), "output": "tanh, scaled to the action space"},
            "train": {"algorithm": args.algo.upper(), "steps": args.steps, "seed": args.seed}, "seed": args.seed,
            "evaluation": {"num_initial_states": int(cfg.eval.num_initial_states), "seed": int(cfg.eval.seed),
                           "safe_rate": metrics["safe_rate"], "energy": metrics["energy"],
                           "return": metrics["return"], "lipschitz": controller_spectral_product(controller),
                           "env_return": {"mean": float(mean), "std": float(std), "episodes": 10}},
            "training": {"frames": args.steps, "wall_time_s": wall}, "machine": machine(),
            "reproduce": "python benchmarks/train_sb3_expert.py " + " ".join(argv or sys.argv[1:])}
    save_json(card, out.with_suffix(".json"))
    print(json.dumps({k: card[k] for k in ("system", "training", "evaluation")}))


if __name__ == "__main__":
    main()
