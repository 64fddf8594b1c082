"""The trainer loop every trainer runs: its patience stops a run whose selection stopped changing, and a stopped run
resumes as stopped."""

import torch

from cocktail.checkpoint import Checkpoint
from cocktail.trainer import TrainLoop


def toy(tmp_path, patience, scores):
    """A loop whose iterate at evaluation k scores ``scores[k]`` (higher S_r is better)."""
    w = torch.zeros(1)
    loop = TrainLoop("toy", iterations=10, eval_every=1, checkpoint=Checkpoint(tmp_path / "ckpt.pt", "toy"),
                     state=lambda: {"w": w.clone()}, load=lambda saved: w.copy_(saved["w"]), patience=patience)
    steps = []

    def step(it):
        steps.append(it)
        w.add_(1.0)

    def evaluate(at):
        loop.offer(f"iteration {at}", at, {"safe_rate": scores[at - 1], "energy": 1.0}, w.clone())

    loop.resume()
    loop.run(step, evaluate)
    return loop, steps


def test_patience_stops_after_that_many_evaluations_without_a_better_iterate(tmp_path):
    scores = [0.5, 0.9, 0.8, 0.7, 0.9, 0.6, 1.0, 1.0, 1.0, 1.0]  # the best (0.9) at 2; 1.0 comes too late
    loop, steps = toy(tmp_path / "a", patience=3, scores=scores)
    assert loop.stopped_at == 5 and steps == [0, 1, 2, 3, 4] and loop.selection.chosen[0] == "iteration 2"
    again, more = toy(tmp_path / "a", patience=3, scores=scores)  # resumed from its checkpoint: stopped, no step
    assert more == [] and again.stopped_at == 5 and again.selection.chosen[0] == "iteration 2"
    full, all_steps = toy(tmp_path / "b", patience=None, scores=scores)
    assert full.stopped_at is None and len(all_steps) == 10 and full.selection.chosen[0] == "iteration 7"


def test_the_loop_splits_its_time_between_steps_validations_and_checkpoints():
    import time

    loop = TrainLoop("toy", iterations=4, eval_every=2)
    total = loop.run(lambda it: time.sleep(0.01), lambda at: time.sleep(0.03))
    split = loop.seconds
    assert set(split) == {"steps", "validation", "checkpoints"}
    # four steps of 10 ms and two validations of 30 ms at least (a sleep never ends early), none counted twice
    assert split["steps"] >= 0.04 and split["validation"] >= 0.06
    assert sum(split.values()) <= total
