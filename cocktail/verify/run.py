"""The ``verify`` stage: the registered verifiers (``VERIFIERS``) on single-network controllers.

``python -m cocktail.verify`` runs it on any controller file; ``cocktail.main stage=verify`` on a run dir's students.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np
import torch
from omegaconf import DictConfig
from torch import nn

from cocktail.config import ConfigError
from cocktail.io import ArtefactError, load_torch, save_bytes, save_json, save_torch
from cocktail.lipschitz import local_lipschitz, sampled_lower_bound, spectral_product
from cocktail.machine import machine
from cocktail.nets import MLPController
from cocktail.plots import grid_image, partition, png_bytes, reach_sets
from cocktail.registry import Registry
from cocktail.systems import ControlSystem, make_plant
from cocktail.verify.affine import NotEnclosable
from cocktail.verify.bernstein import approximate
from cocktail.verify.bounds import as_layers
from cocktail.verify.polar import read_polar
from cocktail.verify.reach import (
    Target,
    certify,
    exact_bounds,
    invariant_set,
    reach,
    return_box,
)

log = logging.getLogger(__name__)


def layers_from_onnx(path: Path) -> list[nn.Module]:
    """Read a feed-forward ONNX controller (Gemm / MatMul+Add, Relu, Tanh, Sigmoid, Mul by a constant), ignoring a
    final clip (Min/Max/Clip: the closed-loop verifiers clip to U themselves)."""
    import onnx
    from onnx import numpy_helper

    try:
        model = onnx.load(str(path))
    except Exception as e:
        raise ArtefactError(f"ONNX file {path} cannot be read: {e}") from e
    consts = {t.name: numpy_helper.to_array(t) for t in model.graph.initializer}
    for node in model.graph.node:
        if node.op_type == "Constant":
            consts[node.output[0]] = numpy_helper.to_array(node.attribute[0].t)
    layers: list[nn.Module] = []

    def linear(W: np.ndarray, b: np.ndarray) -> nn.Linear:
        lin = nn.Linear(W.shape[1], W.shape[0]).double()
        with torch.no_grad():
            lin.weight.copy_(torch.from_numpy(np.array(W, dtype=np.float64)))
            lin.bias.copy_(torch.from_numpy(np.array(b, dtype=np.float64)))
        return lin

    acts = {"Relu": nn.ReLU, "Tanh": nn.Tanh, "Sigmoid": nn.Sigmoid}
    pending = None  # a MatMul waiting for its Add
    for node in model.graph.node:
        op = node.op_type
        if op == "Constant":
            continue
        if op == "Gemm":
            attrs = {a.name: a for a in node.attribute}
            W = consts[node.input[1]]
            if not (attrs.get("transB") and attrs["transB"].i):
                W = W.T
            b = consts[node.input[2]] if len(node.input) > 2 else np.zeros(W.shape[0])
            layers.append(linear(W, b))
        elif op == "MatMul":
            pending = consts[node.input[1]].T
        elif op == "Add" and pending is not None:
            layers.append(linear(pending, consts[node.input[1]]))
            pending = None
        elif op in acts:
            layers.append(acts[op]())
        elif op == "Mul" and any(i in consts for i in node.input):  # a constant scale
            scale = next(consts[i] for i in node.input if i in consts).reshape(-1)
            layers.append(linear(np.diag(scale), np.zeros(len(scale))))
        elif op == "Identity":  # the exporter passes some constants (a buffer such as u_max) through Identity
            if node.input[0] in consts:
                consts[node.output[0]] = consts[node.input[0]]
        elif op in ("Min", "Max", "Clip"):  # the clip to U: the closed-loop verifiers clip themselves
            continue
        else:
            raise ArtefactError(f"{path}: ONNX operator {op} is not supported by the verifiers "
                                "(feed-forward Gemm/MatMul/Add/Relu/Tanh/Sigmoid/Mul networks only; an exported A_W "
                                "or A_S is a mixture of experts, not one network: verify kappa_star instead)")
    if pending is not None:
        layers.append(linear(pending, np.zeros(pending.shape[0])))
    return layers


def load_layers(path: Path) -> list[nn.Module]:
    """A controller file as layers: ONNX, a project checkpoint (distill/*.pt, experts, zoo) or an exported
    ``controllers/<method>.pt``. A mixture (A_W, A_S) is refused with the reason."""
    from cocktail.export import EXPORT_KIND
    from cocktail.nets import CHECKPOINT_KIND, MLPSpec

    path = Path(path)
    if path.suffix == ".onnx":
        if not path.is_file():
            raise ArtefactError(f"ONNX file not found: {path}")
        return layers_from_onnx(path)
    if path.suffix != ".pt":  # the POLAR / ReachNN text format (controllers/<method>.polar, a ReachNN benchmark)
        return read_polar(path)
    ckpt = load_torch(path)
    if ckpt.get("kind") == CHECKPOINT_KIND:
        return as_layers(MLPController.load(path))
    if ckpt.get("kind") == EXPORT_KIND:
        if "spec" not in ckpt:
            raise ArtefactError(f"{path} holds {ckpt['method']}, a mixture of experts (a state-dependent weighting "
                                "of several controllers), not one feed-forward network: the verifiers need a single "
                                "network, such as controllers/kappa_star.pt")
        model = MLPController(MLPSpec(**ckpt["spec"]))
        model.load_state_dict(ckpt["network_state_dict"])
        return as_layers(model)
    raise ArtefactError(f"{path} is not a controller file (kind {ckpt.get('kind')!r}; expected {CHECKPOINT_KIND!r} "
                        f"or {EXPORT_KIND!r})")


def check_input_size(layers: list[nn.Module], plant: ControlSystem, what: str) -> None:
    """A network whose input size is not the plant's state dimension is refused with both numbers."""
    first = next(layer for layer in layers if isinstance(layer, nn.Linear))
    if first.in_features != plant.state_dim:
        raise ArtefactError(f"{what} expects {first.in_features} inputs, but plant {plant.cfg.name} has "
                            f"{plant.state_dim} states")


def initial_box(cfg: DictConfig, plant: ControlSystem) -> tuple[torch.Tensor, torch.Tensor]:
    r = cfg.verifier.reach
    if len(r.init.low):
        return torch.tensor(list(r.init.low), dtype=torch.float64), torch.tensor(list(r.init.high), dtype=torch.float64)
    lo0, hi0 = exact_bounds(plant)["init"]
    c, half = (lo0 + hi0) / 2, (hi0 - lo0) / 2 * r.init_frac
    return c - half, c + half


# name -> verifier(layers, cfg, plant, name, out_dir) -> its figures for verification.json
VERIFIERS = Registry("verifier")


@VERIFIERS.register("lipschitz", label="Lipschitz bounds")
def verify_lipschitz(layers, cfg, plant, name, out_dir) -> dict:
    """Spectral product, certified local bound and sampled lower bound over X0."""
    start = time.perf_counter()
    lo, hi = exact_bounds(plant)["init"]
    return {
        "spectral_product": spectral_product(layers),
        "certified_local_X0": local_lipschitz(layers, lo[None], hi[None]).item(),
        "sampled_lower_X0": sampled_lower_bound(layers, lo, hi),
        "time_s": time.perf_counter() - start,
    }


@VERIFIERS.register("bernstein", label="Bernstein approximation")
def verify_bernstein(layers, cfg, plant, name, out_dir) -> dict:
    """ReachNN's Bernstein polynomial approximation with a sound error bound."""
    b = cfg.verifier.bernstein
    lo, hi = exact_bounds(plant)[b.region]
    if not (lo.isfinite().all() and hi.isfinite().all()):
        raise ConfigError("verifier.bernstein.region: X is unbounded on this plant; use region=init")
    r = approximate(layers, lo.double(), hi.double(), b.degree, b.target_frac * plant.u_high.abs().max().item(),
                    b.max_partitions)
    return {"epsilon": r.epsilon, "degree": r.degree, "partitions": r.partitions,
            "target": r.target, "reached_target": r.reached_target, "time_s": r.time_s}


@VERIFIERS.register("reach", label="reachable sets")
def verify_reach(layers, cfg, plant, name, out_dir) -> dict:
    """Zonotope reachability of the closed loop from an initial box, with splitting."""
    v, names = cfg.verifier, list(cfg.system.state_names)
    lo, hi = initial_box(cfg, plant)
    target = None
    if len(v.reach.target.low):
        target = Target(torch.tensor(list(v.reach.target.low), dtype=torch.float64),
                        torch.tensor(list(v.reach.target.high), dtype=torch.float64), v.reach.target_when)
    r = reach(layers, plant, lo, hi, v.reach.steps, v.reach.max_splits, v.reach.max_generators, v.reach.samples,
              seed=int(cfg.seed), target=target, tightness=v.reach.tightness)
    final_lo, final_hi = r.hull(r.steps)
    fig = reach_sets(r.simulated, [r.hull(t) for t in range(len(r.boxes))], names,
                     f"{cfg.system.name}: {name}, {r.steps} steps, {r.verdict}")
    save_bytes(png_bytes(fig), out_dir / f"reach_{name}.png")
    out = {"verdict": r.verdict, "steps": r.steps, "initial_box": [lo.tolist(), hi.tolist()],
           "property": "stay in X" if target is None else
           f"stay in X and reach {[target.lo.tolist(), target.hi.tolist()]} at {v.reach.target_when} step",
           "partitions": r.partitions, "time_s": r.time_s, "final_box": [final_lo.tolist(), final_hi.tolist()],
           "tightness_final_width_over_simulated": r.tightness}
    if r.counterexample is not None:  # a simulated trajectory that violates the property, to replay
        path = save_json({"controller": name, "violation": r.violation, "initial_state": r.counterexample[0].tolist(),
                          "trajectory": r.counterexample.tolist()}, out_dir / f"counterexample_{name}.json")
        out["counterexample"] = {"violation": r.violation, "file": str(path)}
    return out


@VERIFIERS.register("invariant", label="invariant sets")
def verify_invariant(layers, cfg, plant, name, out_dir) -> dict:
    """A grid union of cells of X that the closed loop maps into itself."""
    v, names = cfg.verifier, list(cfg.system.state_names)
    if not (plant.safe_low.isfinite().all() and plant.safe_high.isfinite().all()):
        return {"skipped": "X is unbounded"}
    r = invariant_set(layers, plant, v.invariant.cells, v.reach.max_generators)
    if plant.state_dim == 2:
        lo, size = r.grid_lo, r.cell_size
        extent = [lo[0].item(), (lo[0] + size[0] * r.cells.shape[0]).item(),
                  lo[1].item(), (lo[1] + size[1] * r.cells.shape[1]).item()]
        fig = grid_image(r.cells, extent, names, f"{cfg.system.name}: {name}, invariant {100 * r.area_fraction:.1f}% of X")
        save_bytes(png_bytes(fig), out_dir / f"invariant_{name}.png")
    return {"area_fraction_of_X": r.area_fraction, "cells_per_dim": v.invariant.cells,
            "iterations": r.iterations, "time_s": r.time_s, "certified": r.area_fraction > 0}


@VERIFIERS.register("certified", label="certified safe rate")
def verify_certified(layers, cfg, plant, name, out_dir) -> dict:
    """The fraction of X0 proved safe for the whole horizon: cells of X0 by reachability with splitting, absorbed
    once inside the certified invariant set (where X is bounded) or a return box, unproved cells searched for a
    counterexample. The partition and the counterexamples go to ``certified_<name>.pt`` (and a 2-D plant's picture to
    ``certified_<name>.png``)."""
    from cocktail.metrics import evaluation_states

    c, v = cfg.verifier.certified, cfg.verifier
    steps = plant.horizon if c.steps is None else c.steps
    start = time.perf_counter()
    bounded = bool(plant.safe_low.isfinite().all() and plant.safe_high.isfinite().all())
    grid = invariant_set(layers, plant, v.invariant.cells, v.reach.max_generators) if bounded else None
    box = return_box(layers, plant, max_generators=v.reach.max_generators, seed=int(cfg.seed))
    absorbers = tuple(a for a in (grid, box) if a is not None)  # an empty grid covers nothing
    r = certify(layers, plant, c.cells, steps, c.max_splits, c.max_boxes, v.reach.max_generators, absorbers,
                c.counterexamples, seed=int(cfg.seed))
    states = evaluation_states(plant, cfg.eval)
    certified_states = r.contains(states).double().mean().item()
    elapsed = time.perf_counter() - start  # the figure and the file below are not part of the verification
    # the partition and one replayable counterexample per falsified box (path and disturbance), for the user to load
    partition_file = save_torch({"boxes_low": r.boxes_lo, "boxes_high": r.boxes_hi, "certified": r.certified,
                                 "falsified": r.falsified, "counterexample_paths": r.counterexample_paths,
                                 "counterexample_disturbances": r.counterexample_disturbances,
                                 "state_names": list(cfg.system.state_names), "steps": steps},
                                out_dir / f"certified_{name}.pt")
    if plant.state_dim == 2:
        fig = partition(r.boxes_lo, r.boxes_hi, r.certified, r.falsified, states, list(cfg.system.state_names),
                        f"{cfg.system.name}: {name}, evaluation states certified {100 * certified_states:.1f}%")
        save_bytes(png_bytes(fig), out_dir / f"certified_{name}.png")
    return {"certified_fraction_of_X0": r.certified_fraction, "falsified_fraction_of_X0": r.falsified_fraction,
            "evaluation_states_certified": certified_states, "steps": steps,
            "cells_per_dim": c.cells, "boxes": len(r.boxes_lo), "rounds": r.rounds,
            "invariant_set": "grid" if grid is not None and grid.area_fraction > 0 else "none",
            "return_box": None if box is None else {"low": box.lo.tolist(), "high": box.hi.tolist(),
                                                    "period": box.period},
            "partition_file": str(partition_file), "time_s": elapsed}


def verify_layers(name: str, layers: list[nn.Module], cfg: DictConfig, plant: ControlSystem, out_dir: Path) -> dict:
    """Run every verifier in ``cfg.verifier.kinds`` (in registry order) on one network.

    A plant whose dynamics use an operation the affine arithmetic cannot enclose makes that verifier report
    ``{"not_verifiable": reason}`` instead of failing the stage.
    """
    out = {}
    for kind in VERIFIERS:
        if kind not in cfg.verifier.kinds:
            continue
        try:
            out[kind] = VERIFIERS[kind].entry(layers, cfg, plant, name, out_dir)
        except NotEnclosable as e:
            log.warning("verify %s: %s not verifiable: %s", name, kind, e)
            out[kind] = {"not_verifiable": str(e)}
    return out


def verify_controllers(cfg: DictConfig, run_dir: Path) -> dict:
    """The ``verify`` stage (also ``python -m cocktail.verify``): ``verifier.path``, or each of
    ``verifier.controllers`` from the run dir; reads the root config."""
    # imported here: methods imports ppo, which only this stage needs
    from cocktail.methods import artefact

    plant = make_plant(cfg.system, cfg.reward)
    if cfg.verifier.path:
        targets = {Path(cfg.verifier.path).stem: Path(cfg.verifier.path)}
    else:
        targets = {m: artefact(run_dir, m) for m in cfg.verifier.controllers}
        for m, path in list(targets.items()):
            if not path.is_file():
                log.info("verify: %s not found (%s); skipped", m, path)
                del targets[m]
    results = {}
    for name, path in targets.items():
        layers = load_layers(path)
        check_input_size(layers, plant, f"controller {path}")
        results[name] = verify_layers(name, layers, cfg, plant, run_dir / "figures")
        log.info("verify %s: %s", name, {k: v.get("time_s") for k, v in results[name].items()})
    out = {"system": cfg.system.name, "seed": int(cfg.seed), "kinds": list(cfg.verifier.kinds), "controllers": results,
           "machine": machine()}
    save_json(out, run_dir / "verification.json")
    return out
