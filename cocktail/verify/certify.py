"""Proofs over all of X0: the certified safe rate (X0 partitioned into boxes, each proved safe for the whole horizon
or falsified by a replayable trajectory), grid invariant sets and return boxes (the sets a proof may end in)."""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass

import torch

from cocktail.systems import PlantModel
from cocktail.verify.reach import bisect, propagate, step_in_batches
from cocktail.verify.sets import exact_bounds, in_X, inside_X
from cocktail.verify.simulate import sample_trajectories, simulate_boxes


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

    @classmethod
    def empty(cls, n: int, steps: int, attacked: bool) -> CertifiedResult:
        """Nothing tried: no box, no counterexample."""
        none, boxes = torch.zeros(0, dtype=torch.bool), torch.zeros(0, n, dtype=torch.float64)
        return cls(0.0, 0.0, boxes, boxes, none, none, 0, 0.0, torch.zeros(0, steps + 1, n, dtype=torch.float64),
                   torch.zeros(0, steps, 2 * n if attacked else n, dtype=torch.float64))

    @classmethod
    def join(cls, parts: list[CertifiedResult]) -> CertifiedResult:
        """The result over the union of disjoint parts of X0, each proved on its own (:func:`certified_parts`)."""
        cat = lambda key: torch.cat([getattr(r, key) for r in parts])  # noqa: E731
        return cls(sum(r.certified_fraction for r in parts), sum(r.falsified_fraction for r in parts),
                   cat("boxes_lo"), cat("boxes_hi"), cat("certified"), cat("falsified"), max(r.rounds for r in parts),
                   sum(r.time_s for r in parts), cat("counterexample_paths"), cat("counterexample_disturbances"))


def _stuck(layers, plant, lo, hi, steps, max_generators, absorbed, attack) -> torch.Tensor:
    """[K]: the boxes whose centre alone is not proved under the attack: the attack's own width defeats the proof
    there, and halving the box (which only narrows the initial set) would not remove it. Worth a round's propagation
    in the first round only: the halves of boxes whose centre was proved mostly have theirs proved too."""
    centre = (lo + hi) / 2
    _, centre_ok = propagate(layers, plant, centre, centre, steps, max_generators, absorbed, attack)
    return ~centre_ok


def _replay(layers, plant, lo, hi, steps, counterexamples, seed, left, falsified, attack):
    """Each falsified box's first sample that leaves X, replayed in float64 and recorded: ``(paths, disturbances)``.
    The replay steps these samples in a smaller batch, whose float rounding may differ: a box stays falsified (in
    ``falsified``, updated in place) only by a recorded path that does leave X (one that grazes X's boundary may
    not, and stays undecided)."""
    boxes = falsified.nonzero()[:, 0]
    first = left[boxes].long().argmax(-1)
    _, p, w = simulate_boxes(layers, plant, lo, hi, steps, counterexamples, seed,
                             record=boxes * counterexamples + first, attack=attack, only_recorded=True)
    shown = ~in_X(plant, p).all(-1)
    falsified[boxes[~shown]] = False
    return p[shown], w[shown]


def certify(layers, plant: PlantModel, cells_per_dim: int, steps: int, max_splits: int = 4,
            max_boxes: int = 20_000, max_generators: int = 40, absorbers: tuple = (),
            counterexamples: int = 16, seed: int = 0, attack: torch.Tensor | None = None,
            initial: tuple[torch.Tensor, torch.Tensor] | None = None) -> CertifiedResult:
    """The certified safe rate: the fraction of X0 (by volume) from which every trajectory provably stays in X.

    X0 is cut into ``cells_per_dim^n`` boxes; all boxes are propagated together (one batched zonotope computation per
    step) for ``steps`` steps, or until a box's set lies inside one of the ``absorbers`` (certified sets a trajectory
    never leaves X from: an :class:`InvariantResult`, a :class:`ReturnBox`). Every box not proved is simulated from
    ``counterexamples`` random states (disturbance sampled): a trajectory that leaves X falsifies it, and is kept.
    Boxes not proved are halved along their widest dimension for up to ``max_splits`` rounds, except those from which
    every sampled trajectory leaves X: so the splitting goes to the undecided boxes and to the *mixed* ones, which hold
    the boundary of the safe region (certified and falsified boxes alike would otherwise hide safe states there).

    With ``attack`` (half-widths [n]) a box is certified only if no observation perturbation within the box at any
    step (and no disturbance) takes a trajectory out of X; the absorbers must then be proved under the same attack,
    and the counterexamples are attacked trajectories (their disturbances hold ``[w, delta]``). A first-round box
    whose centre alone is not proved under the attack is not split: the attack's width, not the box's, defeats the
    proof there.

    ``initial`` (boxes lo, hi [K, n] inside X0) replaces the grid: only those boxes are tried (the rest of X0 counts
    as neither certified nor falsified). Under attack the clean run's certified boxes are a sound and much smaller
    start: an attacked trajectory set contains the clean one, so no other box can be certified under attack.
    """
    start = time.perf_counter()
    n = plant.state_dim
    lo0, hi0 = exact_bounds(plant)["init"]
    safe_lo, safe_hi = exact_bounds(plant)["safe"]
    todo_lo, todo_hi = grid_parts(plant, cells_per_dim, 1)[0] if initial is None else (initial[0].double(),
                                                                                         initial[1].double())
    if not len(todo_lo):  # nothing to try (a part none of whose boxes was certified under a smaller budget)
        return CertifiedResult.empty(n, steps, attack is not None)

    def absorbed(lo, hi):
        return torch.stack([a.covers(lo, hi) for a in absorbers]).any(0)
    # the final partition: (lo, hi, certified, falsified) per round, and the falsified boxes' counterexamples
    parts, paths, disturbances = [], [], []
    rounds = 0
    for depth in range(max_splits + 1):
        rounds = depth + 1
        influence = torch.zeros_like(todo_lo)
        _, ok = propagate(layers, plant, todo_lo, todo_hi, steps, max_generators, absorbed if absorbers else None,
                          attack, influence=influence)
        influence = influence[~ok]
        parts.append((todo_lo[ok], todo_hi[ok], True, False))
        todo_lo, todo_hi = todo_lo[~ok], todo_hi[~ok]
        # the search in float32; each box it falsifies is confirmed below by a float64 replay of its sample
        left, _, _ = simulate_boxes(layers, plant, todo_lo, todo_hi, steps, counterexamples, seed + depth,
                                    attack=attack, dtype=torch.float32)
        hopeless = left.all(-1) & (counterexamples > 0)  # every sample leaves X: splitting would find little
        stuck = torch.zeros_like(hopeless)
        if attack is not None and depth == 0 and (~hopeless).any():  # asked in the first round only: see _stuck
            stuck[~hopeless] = _stuck(layers, plant, todo_lo[~hopeless], todo_hi[~hopeless], steps, max_generators,
                                      absorbed if absorbers else None, attack)
        rest = ~(hopeless | stuck)
        last = not rest.any() or depth == max_splits or 2 * int(rest.sum()) > max_boxes
        leaving = ~rest | last  # the boxes that leave the loop now, falsified if one of their samples left X
        falsified = left.any(-1) & leaving
        if falsified.any():
            p, w = _replay(layers, plant, todo_lo, todo_hi, steps, counterexamples, seed + depth, left, falsified,
                           attack)
            paths.append(p)
            disturbances.append(w)
        parts.append((todo_lo[leaving], todo_hi[leaving], False, falsified[leaving]))
        todo_lo, todo_hi, influence = todo_lo[~leaving], todo_hi[~leaving], influence[~leaving]
        if last:
            break
        todo_lo, todo_hi = bisect(todo_lo, todo_hi, influence)
    boxes_lo, boxes_hi = torch.cat([p[0] for p in parts]), torch.cat([p[1] for p in parts])
    flag = lambda v, k: v if isinstance(v, torch.Tensor) else torch.full((k,), v, dtype=torch.bool)  # noqa: E731
    certified = torch.cat([flag(p[2], len(p[0])) for p in parts])
    falsified = torch.cat([flag(p[3], len(p[0])) for p in parts])
    volume = (boxes_hi - boxes_lo).prod(-1) / (hi0 - lo0).prod()
    none = CertifiedResult.empty(n, steps, attack is not None)  # the shapes of no counterexample
    return CertifiedResult(volume[certified].sum().item(), volume[falsified].sum().item(), boxes_lo, boxes_hi,
                           certified, falsified, rounds, time.perf_counter() - start,
                           torch.cat(paths) if paths else none.counterexample_paths,
                           torch.cat(disturbances) if paths else none.counterexample_disturbances)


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
    """A box B around where the closed loop comes to rest, from every state of which (every disturbance) all
    trajectories provably stay in X for ``period`` steps. If ``returns``, they are also back inside B at step
    ``period``: by induction they then stay in X forever (a *return box*). Otherwise B holds for ``period`` steps
    only, which is all a certificate over at most that many steps needs: a set that enters B at step t must stay in
    X for the remaining steps, fewer than ``period``. Either way it needs no bounded X, unlike the grid
    :func:`invariant_set` (cartpole's X is unbounded in both velocities), and a period of several steps lets an
    oscillating, contracting loop qualify where no one-step invariant box exists."""

    lo: torch.Tensor
    hi: torch.Tensor
    period: int
    time_s: float
    returns: bool = True

    def covers(self, lo: torch.Tensor, hi: torch.Tensor) -> torch.Tensor:
        """[K] whether each box [lo, hi] lies inside B."""
        return ((lo >= self.lo) & (hi <= self.hi)).all(-1)


def return_box(layers, plant: PlantModel, steps: int, fractions=(0.5, 0.25, 0.125, 0.0625, 0.03125, 0.015625),
               cells: int = 3, max_generators: int = 40, samples: int = 1000, seed: int = 0,
               attack: torch.Tensor | None = None) -> ReturnBox | None:
    """The largest box B found that absorbs a certificate over ``steps`` steps (:class:`ReturnBox`): centred where
    simulated trajectories from X0 end up (the median of their last states), with half-widths ``fraction`` x X0's
    half-widths, tried largest first. Its sets are propagated until every sub-box's set is back inside B (a return
    box, safe forever), or for ``steps`` steps inside X (safe for the certificate's horizon), or until one leaves X
    (the next fraction is tried). B is cut into ``cells^n`` boxes for the proof (less wrapping); with ``attack``,
    proved under that observation attack. None if no candidate is proved."""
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
        back = lambda lo, hi: bool(((lo >= b_lo) & (hi <= b_hi)).all())  # noqa: E731  every sub-box's set in B
        # a frozen box (it left X) keeps its set outside X, so ``ok`` is "every set in X so far"
        boxes, ok = propagate(layers, plant, c_lo, torch.minimum(c_lo + size, b_hi), steps, max_generators,
                              attack=attack, until=lambda lo, hi, ok: not ok.all() or back(lo, hi))
        if ok.all():
            return ReturnBox(b_lo, b_hi, len(boxes) - 1, time.perf_counter() - start, back(*boxes[-1]))
    return None


@torch.no_grad()
def invariant_set(layers, plant: PlantModel, cells_per_dim: int, max_generators: int = 40,
                  max_iterations: int = 1000, attack: torch.Tensor | None = None,
                  max_cells: int = 2**18) -> InvariantResult:
    """The largest union of grid cells of X whose one-step successors (all disturbances) stay inside the union.

    Each cell's successor box is over-approximated once (in batches within the memory budget); then cells whose
    successor box is not covered by the remaining cells are removed until nothing changes. The remaining union S
    satisfies successors(S) within S, so it is positively invariant (and inside X) for the closed loop (under
    ``attack``, if given). The grid has ``cells_per_dim`` cells a dimension, fewer where that would exceed
    ``max_cells`` in all (64 a dimension is 2^18 cells in 3-D, 2^24 in 4-D).
    """
    start = time.perf_counter()
    n = plant.state_dim
    lo_x, hi_x = exact_bounds(plant)["safe"]
    if not (lo_x.isfinite().all() and hi_x.isfinite().all()):
        raise ValueError("an invariant set needs a bounded safe set X")
    cells_per_dim = cells_per_dimension(cells_per_dim, n, max_cells)
    size = (hi_x - lo_x) / cells_per_dim
    index = torch.stack(torch.meshgrid(*[torch.arange(cells_per_dim)] * n, indexing="ij"), -1).reshape(-1, n)
    c_lo = lo_x + index * size
    s_lo, s_hi = step_in_batches(layers, plant, c_lo, c_lo + size, max_generators, attack)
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


def cells_per_dimension(cells: int, n: int, max_cells: int | None) -> int:
    """``cells`` a dimension, fewer where ``cells^n`` would exceed ``max_cells`` (None: no cap)."""
    return cells if max_cells is None else max(1, min(cells, int(max_cells ** (1 / n) + 1e-9)))


def grid_parts(plant: PlantModel, cells_per_dim: int, parts: int,
               max_cells: int | None = None) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """X0 cut into ``cells_per_dim^n`` equal boxes (lo, hi [K, n]; fewer a dimension where that exceeds
    ``max_cells``), dealt by their flat index into ``parts`` parts: neighbouring cells go to different parts, so the
    costly ones (along the safe region's boundary) are shared about evenly."""
    n = plant.state_dim
    cells_per_dim = cells_per_dimension(cells_per_dim, n, max_cells)
    lo0, hi0 = exact_bounds(plant)["init"]
    size = (hi0 - lo0) / cells_per_dim
    index = torch.stack(torch.meshgrid(*[torch.arange(cells_per_dim)] * n, indexing="ij"), -1).reshape(-1, n)
    lo = lo0 + index * size
    hi = torch.minimum(lo + size, hi0)
    return [(lo[k::parts], hi[k::parts]) for k in range(parts)]


@dataclass
class PartsProof:
    """The certified verifier's results on some parts of X0 (:func:`certified_parts`), and what it proved first."""

    parts: list[int]  # which parts of X0
    results: list[CertifiedResult]  # one per part
    # {"invariant_set": "grid" or "none", "return_box": its low, high, period, returns, or None}; None: nothing tried
    absorbers: dict | None
    absorbers_s: float  # the seconds spent proving them

    def as_dict(self) -> dict:
        """Tensors, numbers and strings only (what ``torch.load(weights_only=True)`` reads back)."""
        return {"parts": self.parts, "results": [asdict(r) for r in self.results], "absorbers": self.absorbers,
                "absorbers_s": self.absorbers_s}

    @classmethod
    def from_dict(cls, d: dict) -> PartsProof:
        return cls(d["parts"], [CertifiedResult(**r) for r in d["results"]], d["absorbers"], d["absorbers_s"])

    @classmethod
    def join(cls, proofs: list[PartsProof]) -> PartsProof:
        """The proofs of disjoint sets of parts (made in one process or two) as one, its parts in order."""
        order = sorted((k, r) for p in proofs for k, r in zip(p.parts, p.results))
        absorbers = next((p.absorbers for p in proofs if p.absorbers is not None), None)
        return cls([k for k, _ in order], [r for _, r in order], absorbers, sum(p.absorbers_s for p in proofs))

    @property
    def result(self) -> CertifiedResult:
        """The parts' results as one (:meth:`CertifiedResult.join`)."""
        return CertifiedResult.join(self.results)


def certified_parts(layers, plant: PlantModel, v, seed: int = 0, attack: torch.Tensor | None = None,
                    which=None, initial: list[tuple[torch.Tensor, torch.Tensor]] | None = None) -> PartsProof:
    """The certified verifier as ``v`` (``cfg.verifier``) configures it on the parts ``which`` (default: all) of
    X0's grid dealt into ``v.certified.parts`` parts (:func:`grid_parts`), or on ``initial`` (one (lo, hi) per part
    asked for: the boxes certified under a smaller budget). First the grid invariant set (where X is bounded) and a
    return box, once for all the parts; then :func:`certify` on each part alone, for ``v.certified.steps`` (None: the
    horizon) and with its share of ``max_boxes``. A part's result depends on nothing outside it, so the parts can be
    proved in two processes (the verify stage's side lane) with the results of one."""
    c = v.certified
    which = list(range(c.parts)) if which is None else list(which)
    if initial is None:
        cells = grid_parts(plant, c.cells, c.parts, c.max_cells)
        initial = [cells[k] for k in which]
    steps = plant.horizon if c.steps is None else c.steps
    if not any(len(lo) for lo, _ in initial):  # nothing to try: no absorber needed
        return PartsProof(which, [CertifiedResult.empty(plant.state_dim, steps, attack is not None) for _ in initial],
                          None, 0.0)
    start = time.perf_counter()
    generators = v.reach.max_generators if attack is None or c.attack_generators is None else c.attack_generators
    bounded = bool(plant.safe.bounded.all())
    grid = invariant_set(layers, plant, v.invariant.cells, generators, attack=attack,
                         max_cells=v.invariant.max_cells) if bounded else None
    box = return_box(layers, plant, steps, max_generators=generators, seed=seed, attack=attack)
    absorbers = tuple(a for a in (grid, box) if a is not None)  # an empty grid covers nothing
    summary = {"invariant_set": "grid" if grid is not None and grid.area_fraction > 0 else "none",
               "return_box": None if box is None else {"low": box.lo.tolist(), "high": box.hi.tolist(),
                                                       "period": box.period, "returns": box.returns}}
    absorbers_s = time.perf_counter() - start
    results = [certify(layers, plant, c.cells, steps, c.max_splits, -(-c.max_boxes // c.parts), generators,
                       absorbers, c.counterexamples, seed=seed, attack=attack, initial=part) for part in initial]
    return PartsProof(which, results, summary, absorbers_s)


def certified_safe_rate(layers, plant: PlantModel, v, seed: int = 0,
                        attack: torch.Tensor | None = None) -> CertifiedResult:
    """The certified verifier on all of X0 (:func:`certified_parts`, joined), as the verify stage runs it."""
    return certified_parts(layers, plant, v, seed, attack).result
