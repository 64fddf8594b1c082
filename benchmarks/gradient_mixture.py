"""A_W∇ trained again on a run dir whose mix stage is done, under other settings; prints its validation history.

    python benchmarks/gradient_mixture.py RUN mix_gradient.truncate=50 [more overrides]
    python benchmarks/gradient_mixture.py RUN --start fitted_switch mix_gradient.truncate=50

The start is the one the mix stage used (``mix/card.json``: PPO's chosen iterate, read from ``mix/checkpoint.pt``
since ``mix/best.pt`` holds A_W, which may be A_S; or an expert alone), or with ``--start fitted_switch`` A_S fitted
as weights: a weights network regressed onto A_S's one-hot choices on the states of its own closed loop from 256
fresh states of X0 (neither validation nor evaluation states). Trains with the stage's own ``train_closed_loop`` on
the run's validation states and writes nothing into RUN. docs/results.md ("Truncated backpropagation") quotes it.
"""

from __future__ import annotations

import argparse
import copy
import json
import time
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf
from torch import nn

from cocktail.checkpoint import Checkpoint
from cocktail.closed_loop import train_closed_loop
from cocktail.config import register
from cocktail.context import Context
from cocktail.metrics import Selection
from cocktail.mixing import MixedController
from cocktail.ppo import CHECKPOINT_KIND, load_policy, make_weights_net
from cocktail.systems import sample_box

ROOT = Path(__file__).resolve().parents[1]


def ppo_iterate(ctx: Context, run: Path) -> MixedController:
    """PPO's chosen iterate, from the mix stage's checkpoint."""
    _, _, state = Selection(Checkpoint(run / "mix" / "checkpoint.pt", CHECKPOINT_KIND).load(generators={})
                            ["selection"]).chosen
    net = make_weights_net(ctx.plant().obs_dim, len(ctx.experts), "weights", ctx.cfg.mix)
    net.load_state_dict(state)
    return wrap(ctx, net)


def fitted_switch(ctx: Context, run: Path, steps: int = 2000) -> MixedController:
    """A_S's choices, regressed as weights on the states of A_S's own closed loop."""
    plant, bound, k = ctx.plant(), ctx.cfg.mix.bound, len(ctx.experts)
    switch = load_policy(run / "switch" / "best.pt", ctx.experts, plant)
    g = torch.Generator().manual_seed(123)
    with torch.no_grad():
        s, states = sample_box(plant.init_low, plant.init_high, 256, g), []
        for _ in range(plant.horizon):
            states.append(s)
            s = plant.next_state(s, plant.clip_control(switch(s)))
        x = torch.cat(states)
        y = switch.weights(x)
    print(f"A_S runs expert 0 in {y[:, 0].mean().item():.1%} of its {len(x)} closed-loop states")
    torch.manual_seed(0)
    net = make_weights_net(plant.obs_dim, k, "weights", ctx.cfg.mix)
    optim = torch.optim.Adam(net.parameters(), lr=3e-3)
    for _ in range(steps):
        idx = torch.randint(len(x), (1024,), generator=g)
        loss = nn.functional.mse_loss(bound * torch.tanh(net(x[idx])[..., :k]), y[idx])
        optim.zero_grad()
        loss.backward()
        optim.step()
    return wrap(ctx, net)


def wrap(ctx: Context, net: nn.Module) -> MixedController:
    plant = ctx.plant()
    return MixedController(net, ctx.experts, "weights", ctx.cfg.mix.bound, plant.u_low, plant.u_high).eval()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path)
    parser.add_argument("overrides", nargs="*", help="Hydra overrides of mix_gradient (and nothing earlier)")
    parser.add_argument("--start", choices=["stage", "fitted_switch"], default="stage")
    args = parser.parse_intermixed_args()  # the overrides may come before or after --start
    register()
    torch.set_num_threads(1)
    made_with = [o for o in OmegaConf.load(args.run / ".hydra" / "overrides.yaml")
                 if not o.startswith(("stage=", "hydra.", "verifier", "parallel"))]
    with initialize_config_dir(str(ROOT / "conf"), version_base="1.3"):
        cfg = compose("config", overrides=[*made_with, *args.overrides])
    ctx = Context(cfg, args.run)
    card = json.loads((args.run / "mix" / "card.json").read_text())
    start = card["gradient"]["start"] if args.start == "stage" else "fitted_switch"
    if start == "fitted_switch":
        policy = fitted_switch(ctx, args.run)
    elif start == "ppo":
        policy = ppo_iterate(ctx, args.run)
    else:  # an expert alone: the mix stage's own special case
        from cocktail.stages import _single_expert
        policy = _single_expert(ctx, list(ctx.experts).index(start.removeprefix("expert:")))
    policy = copy.deepcopy(policy)
    policy.experts.requires_grad_(False)
    began = time.perf_counter()
    _, out = train_closed_loop(policy, ctx.plant(), cfg.mix_gradient, ctx.validation, "mix_gradient",
                               progress=False)
    print(json.dumps({"start": start, "overrides": args.overrides, "selected": out["selected"],
                      "steps_dropped": out["skipped_steps"], "seconds": round(time.perf_counter() - began),
                      "validation (iteration, S_r, e)": [
                          (h["iteration"], round(h["safe_rate"], 4), round(h.get("energy_normalised") or h["energy"], 2))
                          for h in out["history"]]}))


if __name__ == "__main__":
    main()
