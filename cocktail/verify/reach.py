"""Closed-loop reachability and invariant sets, with zonotopes.

One step of the closed loop ``s' = f(s, clip(kappa(s), U)) + w`` maps a zonotope to a zonotope that contains every
successor: the controller is enclosed by its CROWN linear bounds over the zonotope's box (the gap between the
lower and upper line becomes a remainder), the plant's own dynamics function is evaluated in affine arithmetic
(:mod:`cocktail.verify.affine`, which bounds the nonlinear terms soundly), and the disturbance box is added.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import torch
from torch import nn

from cocktail.systems import ControlSystem
from cocktail.verify.affine import Affine
from cocktail.verify.bounds import crown, forward


def exact_bounds(plant: ControlSystem) -> dict[str, tuple[torch.Tensor, torch.Tensor]]:
    """X0 (``init``), X (``safe``) and U (``control``) as the config states them, in float64: the plant's float32
    buffers round 0.8 up to 0.8000000119 and 0.209 up to 0.2090000063, which would enlarge X and shrink X0."""
    cfg = plant.cfg
    as64 = lambda box: (torch.tensor(list(box.low), dtype=torch.float64),  # noqa: E731
                        torch.tensor(list(box.high), dtype=torch.float64))
    return {"init": as64(cfg.init), "safe": as64(cfg.safe), "control": as64(cfg.control)}


def controller_enclosure(layers: list[nn.Module], Z: Affine, u_low: torch.Tensor, u_high: torch.Tensor) -> Affine:
    """An affine form over Z's symbols containing ``clip(kappa(s), U)`` for every s in Z."""
    lo, hi = Z.box()
    # relaxed on the ranges Z itself allows, not its bounding box; parallel lines, so the gap is a constant per neuron
    b = crown(layers, lo, hi, over=Z, parallel=True)
    A, bias = (b.A_l + b.A_u) / 2, (b.b_l + b.b_u) / 2
    # kappa(s) lies within (A s + bias) +- gap(s), gap(s) = (A_u - A_l)/2 s + (b_u - b_l)/2 >= 0 on Z
    half_A, half_b = (b.A_u - b.A_l) / 2, (b.b_u - b.b_l) / 2
    gap = ((half_A @ Z.c.unsqueeze(-1)).squeeze(-1) + (half_A @ Z.G).abs().sum(-1)
           + (half_A.abs() @ Z.r.unsqueeze(-1)).squeeze(-1) + half_b)
    u = Affine((A @ Z.c.unsqueeze(-1)).squeeze(-1) + bias, A @ Z.G, (A.abs() @ Z.r.unsqueeze(-1)).squeeze(-1) + gap)
    return clip_enclosure(u, u_low, u_high)


def _scaled(u: Affine, slope: torch.Tensor, offset: torch.Tensor, half_gap: torch.Tensor) -> Affine:
    """slope * u + offset +- half_gap, component-wise."""
    return Affine(slope * u.c + offset, slope.unsqueeze(-1) * u.G, slope * u.r + half_gap)


def clip_enclosure(u: Affine, u_low: torch.Tensor, u_high: torch.Tensor) -> Affine:
    """An affine form containing ``clip(x, u_low, u_high)`` for every value x of ``u``. Where u's range crosses a
    bound, the clip is enclosed between its chord and the parallel line through the kink (the ReLU triangle
    relaxation), which keeps the slope, and so the correlation with the state, that an interval would lose:
    a saturating controller's set then does not jump to all of U."""
    a_lo, a_hi = u.box()
    # min(x, high): identity below, constant above, concave across: slope (high - a_lo) / (a_hi - a_lo)
    span = (a_hi - a_lo).clamp_min(1e-300)
    lam = torch.where(a_hi <= u_high, 1.0, torch.where(a_lo >= u_high, 0.0, (u_high - a_lo) / span))
    cross = (a_lo < u_high) & (a_hi > u_high)
    offset = torch.where(a_lo >= u_high, u_high, torch.where(cross, (1 - lam) * (a_lo + u_high) / 2, 0.0))
    u = _scaled(u, lam, offset, torch.where(cross, (1 - lam) * (u_high - a_lo) / 2, 0.0))
    # max(x, low): constant below, identity above, convex across: slope (b_hi - low) / (b_hi - b_lo)
    b_lo, b_hi = u.box()
    span = (b_hi - b_lo).clamp_min(1e-300)
    lam = torch.where(b_lo >= u_low, 1.0, torch.where(b_hi <= u_low, 0.0, (b_hi - u_low) / span))
    cross = (b_lo < u_low) & (b_hi > u_low)
    offset = torch.where(b_hi <= u_low, u_low, torch.where(cross, u_low - lam * (b_lo + u_low) / 2, 0.0))
    return _scaled(u, lam, offset, torch.where(cross, lam * (u_low - b_lo) / 2, 0.0))


def closed_loop_step(layers, plant: ControlSystem, Z: Affine, max_generators: int) -> Affine:
    u = controller_enclosure(layers, Z, *exact_bounds(plant)["control"])
    nxt = plant.enclose_step(Z, u)
    nxt = Affine(nxt.c, nxt.G, nxt.r + plant.disturbance.double())
    return nxt.absorb_remainder().reduce(max_generators)


def inside_X(plant: ControlSystem, lo: torch.Tensor, hi: torch.Tensor) -> torch.Tensor:
    safe_lo, safe_hi = exact_bounds(plant)["safe"]
    return ((lo >= safe_lo) & (hi <= safe_hi)).all(-1)


@dataclass
class Target:
    """The reach part of a reach-avoid property: be inside [lo, hi] at the last step (``when="final"``) or at some
    step (``when="any"``); the avoid part is always leaving X."""

    lo: torch.Tensor
    hi: torch.Tensor
    when: str = "final"

    def proved(self, boxes: list[tuple[torch.Tensor, torch.Tensor]]) -> torch.Tensor:
        """[K]: whether each initial box's reachable boxes (per step, [K, n]) are inside the target as required."""
        lo, hi = torch.stack([b[0] for b in boxes]), torch.stack([b[1] for b in boxes])  # [T + 1, K, n]
        inside = ((lo >= self.lo) & (hi <= self.hi)).all(-1)
        return inside[-1] if self.when == "final" else inside[1:].any(0)

    def met(self, paths: torch.Tensor) -> torch.Tensor:
        """[N]: whether each simulated path ([N, T + 1, n]) meets the target as required."""
        inside = ((paths >= self.lo) & (paths <= self.hi)).all(-1)
        return inside[:, -1] if self.when == "final" else inside[:, 1:].any(1)


@dataclass
class ReachResult:
    verdict: str  # "Safe" (every trajectory stays in X and meets the target), "Unsafe" (a simulated one does not)
    steps: int    # or "Unknown"
    boxes: list[tuple[torch.Tensor, torch.Tensor]]  # per step: (lo, hi) [K, n] of every initial sub-box
    partitions: int
    time_s: float
    simulated: torch.Tensor | None = None  # [N_sim, steps + 1, n]
    tightness: list[float] = field(default_factory=list)  # final width / width of the simulated hull, per dim
    counterexample: torch.Tensor | None = None  # [steps + 1, n], a simulated path that violates the property
    violation: str | None = None  # what it violates: "leaves X" or "misses the target"

    def hull(self, t: int) -> tuple[torch.Tensor, torch.Tensor]:
        lo, hi = self.boxes[t]
        return lo.min(0).values, hi.max(0).values


@torch.no_grad()  # set computations need no autograd graph (about 40% faster)
def _propagate(layers, plant, lo, hi, steps, max_generators, absorbed=None):
    """Per-step boxes of every initial box; a box whose reachable set leaves X is frozen there (inconclusive).

    ``absorbed(lo, hi) -> [K] bool``: boxes for which it holds (inside a certified invariant set) are proved safe
    from then on and are not propagated further.
    """
    Z = Affine.from_box(lo.double(), hi.double())
    cur_lo, cur_hi = Z.box()
    boxes = [(cur_lo.clone(), cur_hi.clone())]
    ok = torch.ones(lo.shape[0], dtype=torch.bool)
    active = torch.arange(lo.shape[0])
    for _ in range(steps):
        if absorbed is not None and active.numel():
            keep = ~absorbed(*Z.box())
            Z, active = Z.select(keep), active[keep]
        if active.numel():
            try:
                Z = closed_loop_step(layers, plant, Z, max_generators)
            except ValueError:  # the enclosure grew so wide that an operation became undefined (1/[-a, b])
                ok[active] = False
                active = active[:0]
            else:
                b_lo, b_hi = Z.box()
                cur_lo[active], cur_hi[active] = b_lo, b_hi
                inside = inside_X(plant, b_lo, b_hi)
                ok[active[~inside]] = False
                Z, active = Z.select(inside), active[inside]
        boxes.append((cur_lo.clone(), cur_hi.clone()))
    return boxes, ok


def _split(lo, hi):
    """Halve each box along its widest dimension (relative to the initial box's widths)."""
    width = hi - lo
    dim = width.argmax(-1)
    mid = (lo + hi).gather(-1, dim.unsqueeze(-1)) / 2
    hi_left, lo_right = hi.clone(), lo.clone()
    hi_left.scatter_(-1, dim.unsqueeze(-1), mid)
    lo_right.scatter_(-1, dim.unsqueeze(-1), mid)
    return torch.cat([lo, lo_right]), torch.cat([hi_left, hi])


def sample_trajectories(layers, plant: ControlSystem, lo, hi, steps: int, samples: int, seed: int = 0) -> torch.Tensor:
    """Closed-loop trajectories from uniform samples of the box [lo, hi] ([n]), disturbance sampled:
    [samples, steps + 1, n]."""
    return simulate_boxes(layers, plant, lo[None], hi[None], steps, samples, seed, record=torch.arange(samples))[1]


def reach(layers, plant: ControlSystem, lo, hi, steps: int, max_splits: int = 6, max_generators: int = 40,
          samples: int = 10_000, seed: int = 0, target: Target | None = None, tightness: float | None = None,
          max_boxes: int = 4096) -> ReachResult:
    """Reachable sets for ``steps`` steps from the box [lo, hi] ([n]): does every trajectory stay in X (and, with a
    ``target``, meet it)? Initial sub-boxes for which either part is unproved are split, up to ``max_splits`` rounds.

    ``tightness``: also split the sub-boxes whose last set reaches further than ``(tightness - 1) / 2`` x the
    simulated hull's width beyond that hull, until the last set's hull is at most ``tightness`` x the simulated
    hull's width in every dimension (or the rounds or ``max_boxes`` run out): the state set is split where it grows.
    """
    start = time.perf_counter()
    # falsify first: a simulated trajectory that leaves X or misses the target settles the verdict (Unsafe), and the
    # property no longer drives splitting
    sims = sample_trajectories(layers, plant, lo, hi, steps, samples, seed)
    safe_lo, safe_hi = exact_bounds(plant)["safe"]
    left = ~((sims >= safe_lo) & (sims <= safe_hi)).all(-1).all(-1)  # [N]
    missed = ~target.met(sims) & ~left if target is not None else torch.zeros_like(left)
    falsified = bool((left | missed).any())
    sim_lo, sim_hi = sims[:, -1].amin(0), sims[:, -1].amax(0)
    slack = None if tightness is None else (tightness - 1) / 2 * (sim_hi - sim_lo)

    def propagate(b_lo, b_hi):
        boxes, ok = _propagate(layers, plant, b_lo, b_hi, steps, max_generators)
        return boxes, ok & target.proved(boxes) if target is not None else ok

    leaf_lo, leaf_hi = lo.double().unsqueeze(0), hi.double().unsqueeze(0)  # the initial sub-boxes
    boxes, ok = propagate(leaf_lo, leaf_hi)
    for _ in range(max_splits):
        split = ~ok if not falsified else torch.zeros_like(ok)
        if slack is not None:
            f_lo, f_hi = boxes[-1]
            split |= ((f_lo < sim_lo - slack) | (f_hi > sim_hi + slack)).any(-1)
        if not split.any() or len(leaf_lo) + split.sum() > max_boxes:
            break
        child_lo, child_hi = _split(leaf_lo[split], leaf_hi[split])
        child_boxes, child_ok = propagate(child_lo, child_hi)
        leaf_lo, leaf_hi = torch.cat([leaf_lo[~split], child_lo]), torch.cat([leaf_hi[~split], child_hi])
        boxes = [(torch.cat([b[0][~split], c[0]]), torch.cat([b[1][~split], c[1]])) for b, c in zip(boxes, child_boxes)]
        ok = torch.cat([ok[~split], child_ok])
    safe = bool(ok.all())
    if safe and falsified:  # a sound enclosure cannot be proved and falsified at once
        raise RuntimeError("reach: a set proved safe contains a simulated trajectory that violates the property")
    verdict, counterexample, violation = "Safe", None, None
    if not safe:
        verdict = "Unsafe" if falsified else "Unknown"
        if falsified:
            i = int((left | missed).nonzero()[0])
            counterexample, violation = sims[i], "leaves X" if left[i] else "misses the target"
    result = ReachResult(verdict, steps, boxes, len(leaf_lo), time.perf_counter() - start, sims,
                         counterexample=counterexample, violation=violation)
    f_lo, f_hi = result.hull(steps)
    result.tightness = ((f_hi - f_lo) / (sim_hi - sim_lo).clamp_min(1e-12)).tolist()
    return result


@dataclass
class CertifiedResult:
    certified_fraction: float  # of X0's volume, proved safe for the whole horizon
    falsified_fraction: float  # of X0's volume, in boxes from which a simulated trajectory leaves X
    boxes_lo: torch.Tensor  # [K, n] the final partition
    boxes_hi: torch.Tensor
    certified: torch.Tensor  # [K] bool
    falsified: torch.Tensor  # [K] bool
    rounds: int
    time_s: float
    # one simulated counterexample per falsified box, in the order of ``falsified.nonzero()``: its path [F, T + 1, n]
    # and the disturbance it met [F, T, n] (so it replays exactly), leaving X at some step
    counterexample_paths: torch.Tensor | None = None
    counterexample_disturbances: torch.Tensor | None = None

    def contains(self, states: torch.Tensor) -> torch.Tensor:
        """[N] whether each state lies in a certified box."""
        s = states.double().unsqueeze(1)
        inside = ((s >= self.boxes_lo) & (s <= self.boxes_hi)).all(-1)  # [N, K]
        return (inside & self.certified).any(-1)


def certify(layers, plant: ControlSystem, cells_per_dim: int, steps: int, max_splits: int = 4,
            max_boxes: int = 20_000, max_generators: int = 40, absorbers: tuple = (),
            counterexamples: int = 16, seed: int = 0) -> CertifiedResult:
    """The certified safe rate: the fraction of X0 (by volume) from which every trajectory provably stays in X.

    X0 is cut into ``cells_per_dim^n`` boxes; all boxes are propagated together (one batched zonotope computation per
    step) for ``steps`` steps, or until a box's set lies inside one of the ``absorbers`` (certified sets a trajectory
    never leaves X from: an :class:`InvariantResult`, a :class:`ReturnBox`). Every box not proved is simulated from
    ``counterexamples`` random states (disturbance sampled): a trajectory that leaves X falsifies it, and is kept.
    Boxes not proved are halved along their widest dimension for up to ``max_splits`` rounds, except those from which
    every sampled trajectory leaves X: so the splitting goes to the undecided boxes and to the *mixed* ones, which hold
    the boundary of the safe region (certified and falsified boxes alike would otherwise hide safe states there).
    """
    start = time.perf_counter()
    n = plant.state_dim
    lo0, hi0 = exact_bounds(plant)["init"]
    size = (hi0 - lo0) / cells_per_dim
    index = torch.stack(torch.meshgrid(*[torch.arange(cells_per_dim)] * n, indexing="ij"), -1).reshape(-1, n)
    todo_lo = lo0 + index * size
    todo_hi = torch.minimum(todo_lo + size, hi0)

    def absorbed(lo, hi):
        return torch.stack([a.covers(lo, hi) for a in absorbers]).any(0)
    # the final partition: (lo, hi, certified, falsified) per round, and the falsified boxes' counterexamples
    parts, paths, disturbances = [], [], []
    rounds = 0
    for depth in range(max_splits + 1):
        rounds = depth + 1
        _, ok = _propagate(layers, plant, todo_lo, todo_hi, steps, max_generators, absorbed if absorbers else None)
        parts.append((todo_lo[ok], todo_hi[ok], True, False))
        todo_lo, todo_hi = todo_lo[~ok], todo_hi[~ok]
        left, _, _ = simulate_boxes(layers, plant, todo_lo, todo_hi, steps, counterexamples, seed + depth)
        hopeless = left.all(-1) & (counterexamples > 0)  # every sample leaves X: splitting would find little
        rest = ~hopeless
        last = not rest.any() or depth == max_splits or 2 * int(rest.sum()) > max_boxes
        falsified = hopeless | (left.any(-1) & last)  # boxes that leave the loop with their counterexample
        boxes = torch.cat([hopeless.nonzero()[:, 0], (falsified & rest).nonzero()[:, 0]])
        if len(boxes):  # each one's first sample that leaves X, replayed and recorded
            first = left[boxes].long().argmax(-1)
            _, p, w = simulate_boxes(layers, plant, todo_lo, todo_hi, steps, counterexamples, seed + depth,
                                     record=boxes * counterexamples + first)
            paths.append(p)
            disturbances.append(w)
        parts.append((todo_lo[hopeless], todo_hi[hopeless], False, True))
        todo_lo, todo_hi = todo_lo[rest], todo_hi[rest]
        if last:
            parts.append((todo_lo, todo_hi, False, falsified[rest]))
            break
        todo_lo, todo_hi = _split(todo_lo, todo_hi)
    boxes_lo, boxes_hi = torch.cat([p[0] for p in parts]), torch.cat([p[1] for p in parts])
    flag = lambda v, k: v if isinstance(v, torch.Tensor) else torch.full((k,), v, dtype=torch.bool)  # noqa: E731
    certified = torch.cat([flag(p[2], len(p[0])) for p in parts])
    falsified = torch.cat([flag(p[3], len(p[0])) for p in parts])
    volume = (boxes_hi - boxes_lo).prod(-1) / (hi0 - lo0).prod()
    return CertifiedResult(volume[certified].sum().item(), volume[falsified].sum().item(), boxes_lo, boxes_hi,
                           certified, falsified, rounds, time.perf_counter() - start,
                           # per round: [hopeless..., last round's falsified rest...], the order of ``parts``
                           torch.cat(paths) if paths else torch.zeros(0, steps + 1, n, dtype=torch.float64),
                           torch.cat(disturbances) if paths else torch.zeros(0, steps, n, dtype=torch.float64))


def simulate_boxes(layers, plant: ControlSystem, lo, hi, steps: int, per_box: int, seed: int = 0,
                   record: torch.Tensor | None = None):
    """``per_box`` closed-loop trajectories from uniform random states of each box ([K, n]), disturbance sampled, all
    in one batch. Returns ``left`` [K, per_box] (whether each leaves X within ``steps``) and, for the samples
    ``record`` (flat indices ``box * per_box + sample``), their paths [R, steps + 1, n] and disturbances [R, steps, n]:
    the same seed replays the same trajectories, so a counterexample found once is recorded by a second call."""
    g = torch.Generator().manual_seed(seed)
    n = lo.shape[-1]
    u01 = torch.rand((len(lo), per_box, n), generator=g, dtype=torch.float64)
    s = (lo.double().unsqueeze(1) + (hi - lo).double().unsqueeze(1) * u01).reshape(-1, n)
    left = torch.zeros(len(s), dtype=torch.bool)
    safe_lo, safe_hi = exact_bounds(plant)["safe"]
    record = torch.zeros(0, dtype=torch.long) if record is None else record
    path, disturbance = [s[record]], []
    with torch.no_grad():
        for _ in range(steps if len(s) else 0):
            u = plant.clip_control(forward(layers, s))
            w = (torch.rand(s.shape, generator=g, dtype=s.dtype) * 2 - 1) * plant.disturbance.double()
            s = torch.nan_to_num(plant.dynamics(s, u, plant.tau, **plant.params) + w, nan=1e9)
            left |= ~((s >= safe_lo) & (s <= safe_hi)).all(-1)
            path.append(s[record])
            disturbance.append(w[record])
    disturbance = torch.stack(disturbance, 1) if disturbance else torch.zeros(len(record), 0, n, dtype=torch.float64)
    return left.reshape(len(lo), per_box), torch.stack(path, 1), disturbance


@dataclass
class InvariantResult:
    cells: torch.Tensor  # [G1, G2, ...] bool: the certified invariant cells
    grid_lo: torch.Tensor
    cell_size: torch.Tensor
    area_fraction: float
    iterations: int
    time_s: float

    def covers(self, lo: torch.Tensor, hi: torch.Tensor) -> torch.Tensor:
        """[K] whether each box [lo, hi] lies inside the union of the invariant cells."""
        G = self.cells.shape[0]
        if not self.cells.any():
            return torch.zeros(lo.shape[0], dtype=torch.bool)
        rel_lo, rel_hi = (lo - self.grid_lo) / self.cell_size, (hi - self.grid_lo) / self.cell_size
        inside = (rel_lo >= 0).all(-1) & (rel_hi <= G).all(-1)
        first = torch.floor(rel_lo).long().clamp(0, G - 1)
        last = (torch.ceil(rel_hi).long() - 1).clamp(0, G - 1)
        return inside & _all_kept(self.cells.double(), first, last)


@dataclass
class ReturnBox:
    """A box B around where the closed loop comes to rest, proved to be a *return box*: from every state of B (every
    disturbance), all trajectories stay in X for ``period`` steps and are back inside B at step ``period``. By
    induction they then stay in X forever, so a reachable set that enters B is safe from then on. It needs no
    bounded X, unlike the grid :func:`invariant_set` (cartpole's X is unbounded in both velocities), and a period
    of several steps lets an oscillating, contracting loop qualify where no one-step invariant box exists."""

    lo: torch.Tensor
    hi: torch.Tensor
    period: int
    time_s: float

    def covers(self, lo: torch.Tensor, hi: torch.Tensor) -> torch.Tensor:
        """[K] whether each box [lo, hi] lies inside B."""
        return ((lo >= self.lo) & (hi <= self.hi)).all(-1)


def return_box(layers, plant: ControlSystem, fractions=(0.5, 0.25, 0.125, 0.0625, 0.03125, 0.015625),
               max_period: int = 400, cells: int = 3, max_generators: int = 40, samples: int = 1000,
               seed: int = 0) -> ReturnBox | None:
    """The largest return box found: centred where simulated trajectories from X0 end up (the median of their last
    states), with half-widths ``fraction`` x X0's half-widths, tried largest first; the period is the first step
    (up to ``max_period``) at which every sub-box's set is back inside B, all earlier sets inside X. B is cut into
    ``cells^n`` boxes for the proof (less wrapping). None if no candidate is proved."""
    start = time.perf_counter()
    lo0, hi0 = exact_bounds(plant)["init"]
    sims = sample_trajectories(layers, plant, lo0, hi0, plant.horizon, samples, seed)
    centre = sims[:, -1].median(0).values
    n = plant.state_dim
    index = torch.stack(torch.meshgrid(*[torch.arange(cells)] * n, indexing="ij"), -1).reshape(-1, n)
    for fraction in fractions:
        half = fraction * (hi0 - lo0) / 2
        b_lo, b_hi = centre - half, centre + half
        if not inside_X(plant, b_lo[None], b_hi[None]).item():
            continue
        size = (b_hi - b_lo) / cells
        c_lo = b_lo + index * size
        boxes, _ = _propagate(layers, plant, c_lo, torch.minimum(c_lo + size, b_hi), max_period, max_generators)
        lo, hi = torch.stack([b[0] for b in boxes[1:]]), torch.stack([b[1] for b in boxes[1:]])  # [T, K, n]
        in_x = inside_X(plant, lo, hi).all(-1)  # [T]: every sub-box's set inside X at step t
        back = ((lo >= b_lo) & (hi <= b_hi)).all(-1).all(-1)
        # a frozen box (it left X) stays outside X, so in_x's running product is "in X up to step t"
        returned = (torch.cumprod(in_x.long(), 0).bool() & back).nonzero()
        if len(returned):
            return ReturnBox(b_lo, b_hi, int(returned[0]) + 1, time.perf_counter() - start)
    return None


@torch.no_grad()
def invariant_set(layers, plant: ControlSystem, cells_per_dim: int, max_generators: int = 40,
                  max_iterations: int = 1000) -> InvariantResult:
    """The largest union of grid cells of X whose one-step successors (all disturbances) stay inside the union.

    Each cell's successor box is over-approximated once; then cells whose successor box is not covered by the
    remaining cells are removed until nothing changes. The remaining union S satisfies successors(S) within S,
    so it is positively invariant (and inside X) for the closed loop.
    """
    start = time.perf_counter()
    n = plant.state_dim
    lo_x, hi_x = exact_bounds(plant)["safe"]
    if not (lo_x.isfinite().all() and hi_x.isfinite().all()):
        raise ValueError("an invariant set needs a bounded safe set X")
    size = (hi_x - lo_x) / cells_per_dim
    index = torch.stack(torch.meshgrid(*[torch.arange(cells_per_dim)] * n, indexing="ij"), -1).reshape(-1, n)
    c_lo = lo_x + index * size
    Z = closed_loop_step(layers, plant, Affine.from_box(c_lo, c_lo + size), max_generators)
    s_lo, s_hi = Z.box()
    inside = inside_X(plant, s_lo, s_hi)
    # index range of the cells a successor box touches
    first = torch.floor((s_lo - lo_x) / size).long().clamp(0, cells_per_dim - 1)
    last = torch.ceil((s_hi - lo_x) / size).long().clamp(1, cells_per_dim) - 1
    keep = inside.clone()
    for iteration in range(1, max_iterations + 1):
        grid = keep.reshape([cells_per_dim] * n).double()
        covered = _all_kept(grid, first, last)
        new_keep = keep & covered
        if torch.equal(new_keep, keep):
            break
        keep = new_keep
    return InvariantResult(keep.reshape([cells_per_dim] * n), lo_x, size, keep.double().mean().item(), iteration,
                           time.perf_counter() - start)


def _all_kept(grid: torch.Tensor, first: torch.Tensor, last: torch.Tensor) -> torch.Tensor:
    """For each index box [first, last] (inclusive), whether every cell in it is kept: an n-D prefix-sum count."""
    n = grid.ndim
    csum = grid
    for d in range(n):
        csum = csum.cumsum(d)
    csum = torch.nn.functional.pad(csum, [1, 0] * n)  # csum[i1+1, ...] = sum of grid[:i1+1, ...]
    total = torch.zeros(first.shape[0], dtype=grid.dtype)
    # inclusion-exclusion over the 2^n corners
    for corner in range(2**n):
        idx, sign = [], 1
        for d in range(n):
            if corner >> d & 1:
                idx.append(first[:, d])
                sign = -sign
            else:
                idx.append(last[:, d] + 1)
        total += sign * csum[tuple(idx)]
    count = (last - first + 1).prod(-1).to(grid.dtype)
    return total >= count - 0.5
