"""The trainers' hot kernels: tanh (torch's, cocktail.nets.tanh) and an Adam step (unfused, fused), and each trainer.

    python benchmarks/kernels.py [--repeats N]                  # the kernels, one by one
    python benchmarks/kernels.py --trainers SYSTEM [--rounds R]  # each trainer with torch's kernels, then cocktail's

One torch thread, float32. The kernels: microseconds per call (the median of 5 blocks of N calls) on the trainers'
batches: a 64-unit layer over a PPO collection step (64 envs), a PPO minibatch (640), a closed-loop step (1,024), a
validation rollout (2,000); Adam over the distillation's student (kappa*'s 25 units) and a 64x64 network. The trainers
(SYSTEM's defaults, shortened: PPO's A_W for 20 iterations, `direct` for 20 on fresh X0 states, a student's fit for
3,000 steps; no validation): seconds, each trainer run with torch's tanh and unfused Adam and with cocktail's in
turn, R rounds in alternating order in one process, so this VM's drift (up to 30 % within minutes) falls on both;
the median of each. docs/benchmarks.md ("Kernels") has the figures.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch
from torch import nn

import cocktail.closed_loop
import cocktail.distill
import cocktail.mixing
import cocktail.nets
import cocktail.ppo
from cocktail.nets import tanh
from cocktail.trainer import adam

KERNELS = {"torch": (torch.tanh, lambda params, lr: torch.optim.Adam(params, lr=lr)), "cocktail": (tanh, adam)}

ROWS = {"PPO collection (64)": 64, "PPO minibatch (640)": 640, "closed-loop step (1,024)": 1024,
        "validation (2,000)": 2000}


def per_call(fn, repeats: int) -> float:
    """Median microseconds per call of ``fn`` over 5 blocks of ``repeats`` calls."""
    fn()
    blocks = []
    for _ in range(5):
        start = time.perf_counter()
        for _ in range(repeats):
            fn()
        blocks.append((time.perf_counter() - start) / repeats * 1e6)
    return statistics.median(blocks)


def tanh_rows(repeats: int) -> list[str]:
    rows = []
    for name, batch in ROWS.items():
        x = torch.randn(batch, 64, requires_grad=True)
        grad = torch.randn(batch, 64)
        rows.append(f"| tanh, {name} x 64 | {per_call(lambda: torch.tanh(x), repeats):.1f} | "
                    f"{per_call(lambda: tanh(x), repeats):.1f} | "
                    f"{per_call(lambda: torch.tanh(x).backward(grad), repeats):.1f} | "
                    f"{per_call(lambda: tanh(x).backward(grad), repeats):.1f} |")
    return rows


def adam_rows(repeats: int) -> list[str]:
    rows = []
    for name, hidden in (("student, 25 units", [25]), ("64 x 64 network", [64, 64])):
        times = []
        for fused in (False, True):
            torch.manual_seed(0)
            sizes = [4, *hidden, 1]
            net = nn.Sequential(*[nn.Linear(a, b) for a, b in zip(sizes[:-1], sizes[1:])])
            for p in net.parameters():
                p.grad = torch.randn_like(p)
            optim = torch.optim.Adam(net.parameters(), lr=1e-3, fused=fused)
            times.append(per_call(optim.step, repeats))
        rows.append(f"| Adam step, {name} | {times[0]:.1f} | {times[1]:.1f} | | |")
    return rows


def use(kernels: str) -> None:
    """Every network's tanh and every trainer's Adam from ``KERNELS[kernels]``."""
    cocktail.nets.tanh = cocktail.mixing.tanh = KERNELS[kernels][0]
    cocktail.ppo.adam = cocktail.closed_loop.adam = cocktail.distill.adam = KERNELS[kernels][1]


def trainers(system: str) -> dict:
    """Name -> a function that runs that trainer once, shortened, on ``system``'s defaults, and returns its seconds."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from conftest import make_cfg  # the project config composed as `python -m cocktail.main` would

    from cocktail.experts import build_experts
    from cocktail.mixing import MixedController
    from cocktail.nets import MLPController, MLPSpec
    from cocktail.systems import make_plant

    cfg = make_cfg(f"system={system}", "mix.total_frames=64000", "mix.eval_every=1000", "mix.patience=null",
                   "direct.iterations=20", "direct.eval_every=1000", "direct.saveable_only=false", "distill.steps=3000")
    plant = make_plant(cfg.system)
    experts = build_experts(cfg.expert, plant)
    d = cfg.direct
    u_max = torch.maximum(plant.u_low.abs(), plant.u_high.abs()).tolist()
    teacher = MixedController(cocktail.ppo.make_weights_net(plant.obs_dim, len(experts), "weights", cfg.mix), experts,
                              "weights", cfg.mix.bound, plant.u_low, plant.u_high)
    buffer = cocktail.distill.collect_teacher_data(teacher, cfg.distill,
                                                   make_plant(cfg.system, cfg.reward, cfg.distill.num_rollouts))

    def no_validation(controller):
        return {"safe_rate": 1.0, "energy": 0.0, "return": 0.0}

    def timed(run) -> float:
        start = time.perf_counter()
        run()
        return time.perf_counter() - start

    def ppo():
        with tempfile.TemporaryDirectory() as out:
            cocktail.ppo.train_policy(make_plant(cfg.system, cfg.reward, cfg.mix.num_envs), experts, "weights",
                                      cfg.mix, Path(out), no_validation, progress=False, resume=False)

    def direct():
        spec = MLPSpec(plant.obs_dim, plant.control_dim, list(d.hidden), d.activation, d.output, u_max)
        cocktail.closed_loop.train_closed_loop(MLPController(spec), plant, d, no_validation, "direct", progress=False)

    def student():
        cocktail.distill.train_student(buffer, cfg.distill, plant, cfg.distill.robust, "student", progress=False)

    return {"PPO (A_W, 20 iterations)": lambda: timed(ppo), "direct (20 iterations)": lambda: timed(direct),
            "distillation (3,000 steps)": lambda: timed(student)}


def trainer_rows(system: str, rounds: int) -> list[str]:
    runs = trainers(system)
    seconds = {(name, k): [] for name in runs for k in KERNELS}
    for r in range(rounds):
        for kernels in (list(KERNELS) if r % 2 == 0 else list(KERNELS)[::-1]):
            use(kernels)
            for name, run in runs.items():
                seconds[name, kernels].append(run())
    use("cocktail")
    return [f"| {name} | {statistics.median(seconds[name, 'torch']):.2f} | "
            f"{statistics.median(seconds[name, 'cocktail']):.2f} |" for name in runs]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=1000, help="calls per timed block")
    parser.add_argument("--trainers", metavar="SYSTEM", help="time each trainer on this system instead")
    parser.add_argument("--rounds", type=int, default=4, help="--trainers: rounds of both kernels")
    args = parser.parse_args()
    if args.repeats <= 0 or args.rounds <= 0:
        parser.error(f"--repeats and --rounds must be positive, got {args.repeats} and {args.rounds}")
    torch.set_num_threads(1)
    if args.trainers:
        print(f"| {args.trainers}: trainer | torch's tanh and Adam (s) | cocktail's (s) |\n|---|---|---|")
        print("\n".join(trainer_rows(args.trainers, args.rounds)))
        return
    print("| kernel | torch (us) | cocktail (us) | torch, with backward | cocktail, with backward |")
    print("|---|---|---|---|---|")
    print("\n".join(tanh_rows(args.repeats) + adam_rows(args.repeats)))


if __name__ == "__main__":
    main()
