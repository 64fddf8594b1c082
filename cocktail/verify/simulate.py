"""Closed-loop trajectories for the verifiers: the falsifier's samples and the counterexample search, seeded so a
trajectory found once replays exactly."""

from __future__ import annotations

import copy

import torch

from cocktail.systems import PlantModel
from cocktail.verify.bounds import forward
from cocktail.verify.sets import in_X


def sample_trajectories(layers, plant: PlantModel, lo, hi, steps: int, samples: int, seed: int = 0) -> torch.Tensor:
    """Closed-loop trajectories from uniform samples of the box [lo, hi] ([n]), disturbance sampled:
    [samples, steps + 1, n]."""
    return simulate_boxes(layers, plant, lo[None], hi[None], steps, samples, seed, record=torch.arange(samples))[1]


def simulate_boxes(layers, plant: PlantModel, lo, hi, steps: int, per_box: int, seed: int = 0,
                   record: torch.Tensor | None = None, attack: torch.Tensor | None = None, only_recorded: bool = False,
                   dtype: torch.dtype = torch.float64):
    """``per_box`` closed-loop trajectories from uniform random states of each box ([K, n]), disturbance sampled, all
    in one batch. Returns ``left`` [K, per_box] (whether each leaves X within ``steps``) and, for the samples
    ``record`` (flat indices ``box * per_box + sample``), their paths [R, steps + 1, n] and disturbances [R, steps, n]:
    the same seed replays the same trajectories, so a counterexample found once is recorded by a second call, which
    with ``only_recorded`` steps those samples alone (its ``left`` then holds for them only).

    A trajectory that has left X is no longer stepped (its verdict is settled; about half the certified verifier's
    time on threed went to them), but every random number is still drawn for it, so the streams, and with them
    every other trajectory, are those of a batch that steps everything.

    With ``attack`` (half-widths [n]) the controller reads ``s + delta``, every delta_i a random sign times attack_i
    (a corner of the box, where a bounded attack is strongest); the disturbances returned then hold
    ``[w, delta]`` [R, steps, 2n], so an attacked counterexample replays exactly too.

    ``dtype=torch.float32`` steps the trajectories (not the random draws) in single precision, about twice as fast:
    for a search whose finds a float64 replay (``record``) then confirms, as the certified verifier's are."""
    if dtype != torch.float64:
        layers = [copy.deepcopy(layer).to(dtype) for layer in layers]
    g = torch.Generator().manual_seed(seed)
    n = lo.shape[-1]
    u01 = torch.rand((len(lo), per_box, n), generator=g, dtype=torch.float64)
    s = (lo.double().unsqueeze(1) + (hi - lo).double().unsqueeze(1) * u01).reshape(-1, n)
    left = torch.zeros(len(s), dtype=torch.bool)
    record = torch.zeros(0, dtype=torch.long) if record is None else record
    recorded = torch.zeros(len(s), dtype=torch.bool)
    recorded[record] = True
    path, disturbance = [s[record]], []
    width = n if attack is None else 2 * n
    with torch.no_grad():
        for t in range(steps if len(s) else 0):
            w = (torch.rand(s.shape, generator=g, dtype=s.dtype) * 2 - 1) * plant.disturbance.double()
            if attack is not None:
                w = torch.cat([w, torch.sign(torch.rand(s.shape, generator=g, dtype=s.dtype) - 0.5) * attack.double()],
                              -1)
            live = (recorded if only_recorded else ~left | recorded).nonzero()[:, 0]
            x, wx = s[live].to(dtype), w[live].to(dtype)
            u = plant.clip_control(forward(layers, x if attack is None else x + wx[:, n:]))
            x = torch.nan_to_num(plant.next_state(x, u, wx[:, :n], step=t), nan=1e9)  # NaN in X: named there
            s[live] = x.double()
            left[live] |= ~in_X(plant, x)
            path.append(s[record])
            disturbance.append(w[record])
    disturbance = torch.stack(disturbance, 1) if disturbance else torch.zeros(len(record), 0, width,
                                                                              dtype=torch.float64)
    return left.reshape(len(lo), per_box), torch.stack(path, 1), disturbance
