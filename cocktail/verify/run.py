"""The ``verify`` stage: the registered verifiers (``VERIFIERS``) on single-network controllers.

``python -m cocktail.verify`` runs it on any controller file; ``cocktail.main stage=verify`` on a run dir's students.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path

import torch
from omegaconf import DictConfig
from torch import nn

from cocktail.affine import NotEnclosable
from cocktail.config import ConfigError, register
from cocktail.io import ArtefactError, load_json, save_bytes, save_json, save_torch
from cocktail.lanes import SideLane
from cocktail.lanes import available as lanes_available
from cocktail.machine import machine
from cocktail.methods import artefact, skipped_on_purpose
from cocktail.metrics import evaluation_states
from cocktail.plots import grid_image, partition, png_bytes, reach_sets
from cocktail.registry import Registry
from cocktail.systems import ControlSystem, make_plant
from cocktail.verify.bernstein import approximate
from cocktail.verify.certify import CertifiedResult, certified_safe_rate, invariant_set
from cocktail.verify.lipschitz import local_lipschitz, sampled_lower_bound, spectral_product
from cocktail.verify.reach import Target, exact_bounds, reach
from cocktail.verify.readers import check_input_size, load_layers

log = logging.getLogger(__name__)


def initial_box(r: DictConfig, plant: ControlSystem) -> tuple[torch.Tensor, torch.Tensor]:
    """The reach verifier's initial box: ``r.init`` (``verifier.reach``), or X0 shrunk to ``r.init_frac``."""
    if len(r.init.low):
        return torch.tensor(list(r.init.low), dtype=torch.float64), torch.tensor(list(r.init.high), dtype=torch.float64)
    lo0, hi0 = exact_bounds(plant)["init"]
    c, half = (lo0 + hi0) / 2, (hi0 - lo0) / 2 * r.init_frac
    return c - half, c + half


@dataclass(frozen=True)
class Job:
    """What a verifier is given besides the network, the plant and ``cfg.verifier`` (never the root config)."""

    name: str  # the controller's name, for file names and titles
    out_dir: Path  # where its figures and files go
    seed: int  # of its sampling (falsification, tightness)
    states: torch.Tensor  # the evaluation states, counted by the certified safe rate


# name -> verifier(layers, plant, v, job) -> its figures for verification.json; ``v`` is ``cfg.verifier``
VERIFIERS = Registry("verifier")


@VERIFIERS.register("lipschitz", label="Lipschitz bounds", input_box=True)
def verify_lipschitz(layers, plant, v: DictConfig, job: Job) -> dict:
    """Spectral product, certified local bound and sampled lower bound over X0."""
    start = time.perf_counter()
    lo, hi = exact_bounds(plant)["init"]
    return {
        "spectral_product": spectral_product(layers),
        "certified_local_X0": local_lipschitz(layers, lo[None], hi[None]).item(),
        "sampled_lower_X0": sampled_lower_bound(layers, lo, hi),
        "time_s": time.perf_counter() - start,
    }


@VERIFIERS.register("bernstein", label="Bernstein approximation", input_box=True)
def verify_bernstein(layers, plant, v: DictConfig, job: Job) -> dict:
    """ReachNN's Bernstein polynomial approximation with a sound error bound."""
    b = v.bernstein
    lo, hi = exact_bounds(plant)[b.region]
    if not (lo.isfinite().all() and hi.isfinite().all()):
        raise ConfigError("verifier.bernstein.region: X is unbounded on this plant; use region=init")
    r = approximate(layers, lo.double(), hi.double(), b.degree, b.target_frac * plant.u_high.abs().max().item(),
                    b.max_partitions)
    return {"epsilon": r.epsilon, "degree": r.degree, "partitions": r.partitions,
            "target": r.target, "reached_target": r.reached_target, "time_s": r.time_s}


@VERIFIERS.register("reach", label="reachable sets", closed_loop=True)
def verify_reach(layers, plant, v: DictConfig, job: Job) -> dict:
    """Zonotope reachability of the closed loop from an initial box, with splitting."""
    names = list(plant.cfg.state_names)
    lo, hi = initial_box(v.reach, plant)
    target = None
    if len(v.reach.target.low):
        target = Target(torch.tensor(list(v.reach.target.low), dtype=torch.float64),
                        torch.tensor(list(v.reach.target.high), dtype=torch.float64), v.reach.target_when)
    r = reach(layers, plant, lo, hi, v.reach.steps, v.reach.max_splits, v.reach.max_generators, v.reach.samples,
              seed=job.seed, target=target, tightness=v.reach.tightness)
    final_lo, final_hi = r.hull(r.steps)
    fig = reach_sets(r.simulated, [r.hull(t) for t in range(len(r.boxes))], names,
                     f"{plant.cfg.name}: {job.name}, {r.steps} steps, {r.verdict}")
    save_bytes(png_bytes(fig), job.out_dir / f"reach_{job.name}.png")
    out = {"verdict": r.verdict, "steps": r.steps, "initial_box": [lo.tolist(), hi.tolist()],
           "property": "stay in X" if target is None else
           f"stay in X and reach {[target.lo.tolist(), target.hi.tolist()]} at {v.reach.target_when} step",
           "partitions": r.partitions, "time_s": r.time_s, "final_box": [final_lo.tolist(), final_hi.tolist()],
           "tightness_final_width_over_simulated": r.tightness}
    if r.counterexample is not None:  # a simulated trajectory that violates the property, to replay
        path = save_json({"controller": job.name, "violation": r.violation,
                          "initial_state": r.counterexample[0].tolist(), "trajectory": r.counterexample.tolist()},
                         job.out_dir / f"counterexample_{job.name}.json")
        out["counterexample"] = {"violation": r.violation, "file": str(path)}
    return out


@VERIFIERS.register("invariant", label="invariant sets", closed_loop=True)
def verify_invariant(layers, plant, v: DictConfig, job: Job) -> dict:
    """A grid union of cells of X that the closed loop maps into itself."""
    names = list(plant.cfg.state_names)
    if not (plant.safe_low.isfinite().all() and plant.safe_high.isfinite().all()):
        return {"skipped": "X is unbounded"}
    r = invariant_set(layers, plant, v.invariant.cells, v.reach.max_generators)
    if plant.state_dim == 2:
        lo, size = r.grid_lo, r.cell_size
        extent = [lo[0].item(), (lo[0] + size[0] * r.cells.shape[0]).item(),
                  lo[1].item(), (lo[1] + size[1] * r.cells.shape[1]).item()]
        fig = grid_image(r.cells, extent, names,
                         f"{plant.cfg.name}: {job.name}, invariant {100 * r.area_fraction:.1f}% of X")
        save_bytes(png_bytes(fig), job.out_dir / f"invariant_{job.name}.png")
    return {"area_fraction_of_X": r.area_fraction, "cells_per_dim": v.invariant.cells,
            "iterations": r.iterations, "time_s": r.time_s, "certified": r.area_fraction > 0}


@VERIFIERS.register("certified", label="certified safe rate", closed_loop=True)
def verify_certified(layers, plant, v: DictConfig, job: Job) -> dict:
    """The fraction of X0 proved safe for the whole horizon: cells of X0 by reachability with splitting, absorbed
    once inside the certified invariant set (where X is bounded) or a return box, unproved cells searched for a
    counterexample; then the same under each observation attack budget of ``certified.eps`` (``under_attack``). The
    partition and the counterexamples go to ``certified_<name>.pt`` (``certified_<name>_eps<eps>.pt``; a 2-D plant's
    picture beside it)."""
    out, clean = certified_rate(layers, plant, v, job, None, "")
    out["under_attack"] = {}
    # each budget starts from the boxes certified under the one below it (clean first): a set attacked within eps
    # contains the one attacked within any smaller budget, so no other box can be certified, and a counterexample
    # found under the smaller budget is one under eps too
    below, falsified, source = clean, clean.falsified_fraction, "the boxes certified without attack"
    for eps in sorted(v.certified.eps):
        if not below.certified.any():
            out["under_attack"][f"{eps:g}"] = {
                "certified_fraction_of_X0": 0.0, "falsified_fraction_of_X0": falsified,
                "evaluation_states_certified": 0.0, "time_s": 0.0, "tried": f"nothing: none of {source}"}
            continue
        initial = (below.boxes_lo[below.certified], below.boxes_hi[below.certified])
        attacked, below = certified_rate(layers, plant, v, job, eps * plant.attack_scale.double(), f"_eps{eps:g}",
                                         initial)
        falsified = attacked["falsified_fraction_of_X0"] = attacked["falsified_fraction_of_X0"] + falsified
        out["under_attack"][f"{eps:g}"] = {**attacked, "tried": source}
        source = f"the boxes certified at eps {eps:g}"
    out["total_time_s"] = out["time_s"] + sum(a["time_s"] for a in out["under_attack"].values())
    return out


def certified_rate(layers, plant, v: DictConfig, job: Job, attack: torch.Tensor | None, suffix: str,
                   initial: tuple[torch.Tensor, torch.Tensor] | None = None) -> tuple[dict, CertifiedResult]:
    """One certified safe rate (clean, or under the observation attack with half-widths ``attack``, tried on the
    ``initial`` boxes only: those certified under no or a smaller attack), with the verifier's result."""
    c = v.certified
    steps = plant.horizon if c.steps is None else c.steps
    start = time.perf_counter()
    r, grid, box = certified_safe_rate(layers, plant, v, job.seed, attack, initial)
    certified_states = r.contains(job.states).double().mean().item()
    elapsed = time.perf_counter() - start  # the figure and the file below are not part of the verification
    # the partition and one replayable counterexample per falsified box (path and disturbance), for the user to load
    partition_file = save_torch({"boxes_low": r.boxes_lo, "boxes_high": r.boxes_hi, "certified": r.certified,
                                 "falsified": r.falsified, "counterexample_paths": r.counterexample_paths,
                                 "counterexample_disturbances": r.counterexample_disturbances,
                                 "attack": attack, "state_names": list(plant.cfg.state_names), "steps": steps},
                                job.out_dir / f"certified_{job.name}{suffix}.pt")
    if plant.state_dim == 2:
        under = "" if attack is None else f" under attack {suffix.removeprefix('_eps')}"
        fig = partition(r.boxes_lo, r.boxes_hi, r.certified, r.falsified, job.states, list(plant.cfg.state_names),
                        f"{plant.cfg.name}: {job.name}{under}, evaluation states certified {100 * certified_states:.1f}%")
        save_bytes(png_bytes(fig), job.out_dir / f"certified_{job.name}{suffix}.png")
    return {"certified_fraction_of_X0": r.certified_fraction, "falsified_fraction_of_X0": r.falsified_fraction,
            "evaluation_states_certified": certified_states, "steps": steps,
            "cells_per_dim": c.cells, "boxes": len(r.boxes_lo), "rounds": r.rounds,
            "invariant_set": "grid" if grid is not None and grid.area_fraction > 0 else "none",
            "return_box": None if box is None else {"low": box.lo.tolist(), "high": box.hi.tolist(),
                                                    "period": box.period, "returns": box.returns},
            "partition_file": str(partition_file), "time_s": elapsed}, r


def not_applicable(kind: str, plant: ControlSystem) -> str | None:
    """Why verifier ``kind`` cannot run on this plant at all (None if it can): a closed-loop verifier needs the
    plant's dynamics in torch, and a bound over X0 needs controllers that read X0's states."""
    extra = VERIFIERS[kind].extra
    if extra.get("closed_loop") and plant.black_box is not None:
        return plant.black_box
    if extra.get("input_box") and plant.maps_observation:
        return f"{plant.cfg.name}'s controllers read observations (system.observation), not the states of X0"
    return None


def verify_layers(layers: list[nn.Module], plant: ControlSystem, v: DictConfig, job: Job) -> dict:
    """Run every verifier in ``v.kinds`` (``cfg.verifier``; in registry order) on one network.

    A plant whose dynamics use an operation the affine arithmetic cannot enclose makes that verifier report
    ``{"not_verifiable": reason}`` instead of failing the stage.
    """
    out = {}
    for kind in VERIFIERS:
        if kind not in v.kinds:
            continue
        reason = not_applicable(kind, plant)
        if reason is not None:
            out[kind] = {"not_verifiable": reason}
            continue
        try:
            out[kind] = VERIFIERS[kind].entry(layers, plant, v, job)
        except NotEnclosable as e:
            log.warning("verify %s: %s not verifiable: %s", job.name, kind, e)
            out[kind] = {"not_verifiable": str(e)}
    return out


def verify_controllers(cfg: DictConfig, run_dir: Path) -> dict:
    """The ``verify`` stage (also ``python -m cocktail.verify``): ``verifier.path``, or each of
    ``verifier.controllers`` from the run dir; reads the root config. With ``parallel=true`` (and two controllers or
    more to certify on a grid of 64 cells or more) a second process verifies about half of them by network weight
    (:func:`balanced_half`). The results join those already in the run dir's ``verification.json`` (another
    verifier's are kept); verifying nothing is an error."""
    if cfg.verifier.path:
        targets = {Path(cfg.verifier.path).stem: Path(cfg.verifier.path)}
    else:
        targets = {m: artefact(run_dir, m) for m in cfg.verifier.controllers}
        missing = {m: p for m, p in targets.items() if not p.is_file()}
        if missing == targets:
            raise ArtefactError(f"nothing to verify: none of verifier.controllers {list(targets)} is in {run_dir} "
                                f"(looked for {', '.join(str(p) for p in targets.values())}); give a run dir with "
                                "hydra.run.dir=... or a file with verifier.path=...")
        for m, path in missing.items():
            if not skipped_on_purpose(run_dir, m):
                log.info("verify: %s not found (%s); skipped", m, path)
            del targets[m]
    names = list(targets)
    # a second process pays where certification takes longer than starting one (about 5 s): a grid of 64 cells or more
    costly = "certified" in cfg.verifier.kinds and cfg.verifier.certified.cells ** len(cfg.system.state_names) >= 64
    side = balanced_half(targets) if cfg.parallel and costly and lanes_available() and len(names) > 1 else []
    part = run_dir / "verify" / "side_lane.json"
    part.unlink(missing_ok=True)
    lane = SideLane(verify_some, (cfg, run_dir, {n: targets[n] for n in side}, part), f"verify {', '.join(side)}",
                    run_dir / "main.log") if side else None
    try:
        results = verify_some(cfg, run_dir, {n: targets[n] for n in names if n not in side})
        if lane is not None:
            lane.wait_for(part, "verify")
            results.update(load_json(part))
    finally:
        if lane is not None:
            lane.close()
    path = run_dir / "verification.json"
    before = load_json(path) if path.is_file() else {}
    if (before.get("system"), before.get("seed")) == (cfg.system.name, int(cfg.seed)):  # the same run's: merged
        for name, entry in before.get("controllers", {}).items():
            results[name] = {**entry, **results.get(name, {})}
    kinds = sorted(set(before.get("kinds", [])) | set(cfg.verifier.kinds)) if "controllers" in before else list(
        cfg.verifier.kinds)
    out = {"system": cfg.system.name, "seed": int(cfg.seed), "kinds": kinds,
           "controllers": {n: results[n] for n in sorted(results, key=lambda n: (n not in names, n))},
           "machine": machine()}
    save_json(out, path)
    return out


def balanced_half(targets: dict[str, Path]) -> list[str]:
    """The controllers for the second process: largest first, each to the lighter of the two, weighing a network by
    its weights (a bound's cost grows with the widths' products: a 2x64 direct outweighs both 25-unit students)."""
    cost = {n: sum(x.weight.numel() for x in load_layers(p) if isinstance(x, nn.Linear)) for n, p in targets.items()}
    load, side = [0, 0], []
    for name in sorted(cost, key=lambda n: -cost[n]):
        lane = int(load[1] < load[0])
        load[lane] += cost[name]
        if lane:
            side.append(name)
    return side


def verify_some(cfg: DictConfig, run_dir: Path, targets: dict[str, Path], out: Path | None = None) -> dict:
    """Every verifier of ``cfg.verifier.kinds`` on each controller file of ``targets`` (name -> path); with ``out``
    (the side lane's share) the results also go there."""
    if out is not None:  # a new process: the config's resolvers and the thread count, as in the main one
        register()
        torch.set_num_threads(cfg.num_threads)
    plant = make_plant(cfg.system, cfg.reward)
    states = evaluation_states(plant, cfg.eval)
    results = {}
    for name, path in targets.items():
        layers = load_layers(path)
        check_input_size(layers, plant, f"controller {path}")
        results[name] = verify_layers(layers, plant, cfg.verifier, Job(name, run_dir / "figures", int(cfg.seed), states))
        log.info("verify %s: %s", name, {k: v.get("total_time_s", v.get("time_s")) for k, v in results[name].items()})
    if out is not None:
        save_json(results, out)
    return results
