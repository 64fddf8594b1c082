"""Train a Stable-Baselines3 TD3 expert on the Segway env, as you would without Cocktail.

    python -m my_envs.train_expert --steps 5000 --out experts/td3.zip   # from docs/examples/user_env
"""

import argparse
from pathlib import Path

from stable_baselines3 import TD3
from stable_baselines3.common.logger import Logger

from my_envs.segway import Segway

if __name__ == "__main__":
    p = argparse.ArgumentParser()
    p.add_argument("--steps", type=int, default=5000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=Path("experts/td3.zip"))
    args = p.parse_args()
    model = TD3("MlpPolicy", Segway(), seed=args.seed, learning_starts=min(1000, args.steps // 2),
                policy_kwargs={"net_arch": [32, 32]}, verbose=0)
    model.set_logger(Logger(folder=None, output_formats=[]))  # no log files (SB3 would make an empty /tmp/SB3-<time>)
    model.learn(total_timesteps=args.steps)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    model.save(args.out)
    print(f"saved {args.out}")
