"""The trainers' hot kernels timed one by one: torch's tanh against 2 sigmoid(2x) - 1, an Adam step unfused and fused.

    python benchmarks/kernels.py [--repeats N]

One torch thread, float32, microseconds per call (the median of 5 blocks of N calls), on the trainers' batches: a
64-unit layer over a PPO collection step (64 envs), a PPO minibatch (640), a closed-loop step (1,024), a validation
rollout (2,000), forward alone and with the backward pass; Adam over the distillation's student (kappa*'s 25 units)
and a 64x64 network. Both replacements change the rounding, and with it what the pipeline hands back:
docs/benchmarks.md ("Kernels") has the figures and why the pipeline keeps torch's.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
from torch import nn

ROWS = {"PPO collection (64)": 64, "PPO minibatch (640)": 640, "closed-loop step (1,024)": 1024,
        "validation (2,000)": 2000}


class SigmoidTanh(torch.autograd.Function):
    """tanh as ``2 sigmoid(2x) - 1``, with tanh's own backward (``grad * (1 - y^2)``)."""

    @staticmethod
    def forward(ctx, x: torch.Tensor) -> torch.Tensor:
        y = torch.sigmoid(2 * x).mul_(2).sub_(1)
        ctx.save_for_backward(y)
        return y

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> torch.Tensor:
        (y,) = ctx.saved_tensors
        return torch.ops.aten.tanh_backward(grad, y)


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
        error = (SigmoidTanh.apply(x).double() - torch.tanh(x.double())).abs().max().item()
        rows.append(f"| tanh, {name} x 64 | {per_call(lambda: torch.tanh(x), repeats):.1f} | "
                    f"{per_call(lambda: SigmoidTanh.apply(x), repeats):.1f} | "
                    f"{per_call(lambda: torch.tanh(x).backward(grad), repeats):.1f} | "
                    f"{per_call(lambda: SigmoidTanh.apply(x).backward(grad), repeats):.1f} | {error:.1e} |")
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
        rows.append(f"| Adam step, {name} | {times[0]:.1f} | {times[1]:.1f} | | | |")
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=1000, help="calls per timed block")
    args = parser.parse_args()
    if args.repeats <= 0:
        parser.error(f"--repeats must be positive, got {args.repeats}")
    torch.set_num_threads(1)
    print("| kernel | torch's (us) | the replacement (us) | torch's, with backward | the replacement's | max error |")
    print("|---|---|---|---|---|---|")
    print("\n".join(tanh_rows(args.repeats) + adam_rows(args.repeats)))


if __name__ == "__main__":
    main()
