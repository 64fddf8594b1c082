"""The loop every trainer runs: PPO's mixing and switching, the closed-loop trainers (refine, direct, A_W∇), DDPG.

What differs between them is one iteration (:meth:`TrainLoop.run`'s ``step``) and what is scored on validation
(its ``evaluate``); the bookkeeping is here once: resuming from the last checkpoint (the trainer's own state, the
selection of iterates, the validation history and the random generators), the cadence of evaluations and
checkpoints, the progress bar, and the scalar log held until the checkpoint that covers it (:class:`HeldLog`).

Examples:
    >>> import torch
    >>> w = torch.zeros(1, requires_grad=True)
    >>> opt = torch.optim.SGD([w], lr=0.5)
    >>> loop = TrainLoop("toy", iterations=4, eval_every=2)
    >>> def step(it):
    ...     opt.zero_grad(); ((w - 1) ** 2).sum().backward(); opt.step()
    >>> def evaluate(it):
    ...     loop.offer(f"iteration {it}", it, {"safe_rate": 1.0, "energy": float((w - 1).abs())}, w.detach().clone())
    >>> _ = loop.run(step, evaluate)
    >>> loop.selection.chosen[0], [h["iteration"] for h in loop.history]
    ('iteration 4', [2, 4])
"""

from __future__ import annotations

import logging
import math
import time
from typing import Callable

import torch

from cocktail.checkpoint import Checkpoint, HeldLog
from cocktail.metrics import Selection
from cocktail.progress import progress_bar

log = logging.getLogger("cocktail")


class TrainLoop:
    """Iterations ``[done, iterations)`` of one trainer, resumable.

    Args:
        tag: the trainer's name in logs, progress bars and logged scalars (``"mix"``, ``"refine"``, ``"DDPG ddpg_a"``).
        iterations: how many steps make the whole run.
        eval_every: ``evaluate`` after every this many steps, and after the last.
        checkpoint: where the run is saved (None: it is not); ``state() -> dict`` and ``load(dict)`` save and
            restore the trainer's own part (optimisers, schedulers, networks), ``generators`` its random streams.
        checkpoint_every: checkpoint after every this many steps (None: after each evaluation), and after the last.
        history_key: the name of the step counter in each validation record (``"iteration"``, or PPO's ``"frames"``).
        patience: stop after this many evaluations in a row that did not change the selection's choice (None: run
            every step); the run then ends as at its last step, checkpointed, with ``stopped_at`` set.
    """

    def __init__(self, tag: str, iterations: int, eval_every: int, *, checkpoint: Checkpoint | None = None,
                 state: Callable[[], dict] = dict, load: Callable[[dict], None] = lambda saved: None,
                 generators: dict[str, torch.Generator] | None = None, logger=None, progress: bool = False,
                 checkpoint_every: int | None = None, history_key: str = "iteration", patience: int | None = None):
        self.tag, self.iterations, self.eval_every = tag, int(iterations), max(1, int(eval_every))
        self.checkpoint, self.state, self.load, self.generators = checkpoint, state, load, generators or {}
        self.checkpoint_every, self.history_key, self.progress = checkpoint_every, history_key, progress
        self.held = HeldLog(logger)  # logged once the checkpoint covers it
        self.selection, self.history, self.done = Selection(), [], 0
        self.patience, self.stale, self.stopped_at = patience, 0, None  # stale: evaluations since the choice changed
        # where run()'s time went (this process's steps; a resumed run's earlier part is not in it)
        self.seconds = {"steps": 0.0, "validation": 0.0, "checkpoints": 0.0}

    def resume(self) -> int:
        """Restore the last checkpoint, if there is one; returns the steps it had done (0 without one)."""
        if self.checkpoint is None or not self.checkpoint.exists():
            return 0
        saved = self.checkpoint.load(generators=self.generators)
        self.load(saved)
        self.selection, self.history, self.done = Selection(saved["selection"]), saved["history"], saved["iteration"]
        self.stale, self.stopped_at = saved.get("stale", 0), saved.get("stopped_at")
        log.info("%s: resuming at iteration %d of %d (%s)", self.tag, self.done, self.iterations, self.checkpoint.path)
        return self.done

    def save(self, iteration: int) -> None:
        """Checkpoint after ``iteration`` steps, then release the log it covers."""
        if self.checkpoint is not None:
            self.checkpoint.save({**self.state(), "selection": self.selection.kept, "history": self.history,
                                  "iteration": iteration, "stale": self.stale,
                                  "stopped_at": self.stopped_at}, generators=self.generators)
        self.held.flush()

    def offer(self, label: str, at: int, metrics: dict, candidate) -> bool:
        """Record an iterate's validation ``metrics`` (at step counter ``at``), log them, offer ``candidate`` to the
        selection; returns whether the chosen iterate changed."""
        self.history.append({self.history_key: at, **metrics})
        for k, v in metrics.items():
            if isinstance(v, float) and math.isfinite(v):
                self.held.log_scalar(f"{self.tag}/validation/{k}", v, step=at)
        changed = self.selection.offer(label, metrics, candidate)
        self.stale = 0 if changed else self.stale + 1
        return changed

    def run(self, step: Callable[[int], None], evaluate: Callable[[int], None]) -> float:
        """``step(it)`` for every step not done yet; ``evaluate(it + 1)`` and checkpoints at their cadence. Returns
        the seconds it took; :attr:`seconds` splits them between the steps, the validations and the checkpoints."""
        start = time.perf_counter()
        bar = progress_bar(total=self.iterations, initial=self.done, desc=self.tag, show=self.progress)
        clock = time.perf_counter
        for it in range(self.done, self.iterations if self.stopped_at is None else self.done):  # a stopped run is done
            t = clock()
            step(it)
            self.seconds["steps"] += clock() - t
            bar.update()
            last = it + 1 == self.iterations
            evaluated = (it + 1) % self.eval_every == 0 or last
            if evaluated:
                t = clock()
                evaluate(it + 1)
                self.seconds["validation"] += clock() - t
                if not last and self.patience is not None and self.stale >= self.patience:
                    self.stopped_at, last = it + 1, True
                    log.info("%s: stopped at iteration %d of %d: no better iterate on validation in %d evaluations",
                             self.tag, it + 1, self.iterations, self.stale)
            if (self.checkpoint_every is None and evaluated) or last or (
                    self.checkpoint_every is not None and (it + 1) % self.checkpoint_every == 0):
                t = clock()
                self.save(it + 1)
                self.seconds["checkpoints"] += clock() - t
            if self.stopped_at is not None:
                break
        bar.close()
        self.held.flush()
        return time.perf_counter() - start
