"""A second process for the pipeline's independent stages (``parallel=true``): the run uses both cores.

A_S (``switch``) and the ``direct`` baseline need nothing the chain ``mix -> distill -> refine`` makes, so they run
in a side lane while the main process runs the chain; the main process waits for them only where it needs them
(A_S when A_W is selected, ``direct`` before ``evaluate``). Every stage seeds its own randomness, so the results are
those of the one-process pipeline (``tests/test_sweeps.py`` compares them).

The lane writes its stages' markers and artefacts into the run dir like the main process, and logs to the run's
``main.log``. It dies with the main process (Linux ``PR_SET_PDEATHSIG``), so a killed run leaves no orphan behind,
and a restart resumes both lanes from their markers and checkpoints. Elsewhere the pipeline runs in one process.
"""

from __future__ import annotations

import ctypes
import logging
import multiprocessing
import os
import signal
import sys
import time
from pathlib import Path
from typing import Callable

from omegaconf import DictConfig

from cocktail.io import ArtefactError, load_json

log = logging.getLogger("cocktail")

PR_SET_PDEATHSIG = 1


def available() -> bool:
    """A side lane needs Linux (to tie its life to the main process) and a second core."""
    return sys.platform == "linux" and (multiprocessing.cpu_count() or 1) >= 2


def _die_with(parent: int) -> None:
    ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL)
    if os.getppid() != parent:  # the main process died before the line above
        os._exit(1)


def _lane_main(run_stages: Callable, cfg: DictConfig, run_dir: Path, stages: list, log_file: Path,
               parent: int) -> None:
    _die_with(parent)
    handler = logging.FileHandler(log_file)
    handler.setFormatter(logging.Formatter("[%(asctime)s][%(name)s][%(levelname)s] - (side lane) %(message)s"))
    logging.basicConfig(level=logging.INFO, handlers=[handler])
    try:
        run_stages(cfg, run_dir, stages)
    except BaseException:
        log.exception("side lane: %s failed", ", ".join(s.value for s in stages))
        sys.exit(1)


class SideLane:
    """``stages`` run in order in a second process by ``run_stages(cfg, run_dir, stages)``, which writes each one's
    marker ``run_dir/stages/<stage>.json``; :meth:`wait_for` returns a stage's summary once its marker is there."""

    def __init__(self, run_stages: Callable, cfg: DictConfig, run_dir: Path, stages: list):
        self.run_dir, self.stages = run_dir, stages
        self.log_file = run_dir / "main.log"
        self.process = multiprocessing.get_context("spawn").Process(
            target=_lane_main, args=(run_stages, cfg, run_dir, stages, self.log_file, os.getpid()), daemon=True)
        self.process.start()
        log.info("side lane: %s run in a second process (pid %d)", ", ".join(s.value for s in stages),
                 self.process.pid)

    def __contains__(self, stage) -> bool:
        return stage in self.stages

    def wait_for(self, stage) -> dict:
        marker = self.run_dir / "stages" / f"{stage.value}.json"
        waited = time.perf_counter()
        while not marker.is_file():
            if not self.process.is_alive() and not marker.is_file():
                raise ArtefactError(f"the side lane stopped (exit code {self.process.exitcode}) before {stage.value} "
                                    f"finished; its error is in {self.log_file}")
            time.sleep(0.2)
        if time.perf_counter() - waited > 1:
            log.info("%s: waited %.0f s for the side lane", stage.value, time.perf_counter() - waited)
        return load_json(marker)

    def close(self) -> None:
        """Stop the lane if it still runs (the main process failed or was interrupted), else reap it."""
        if self.process.is_alive():
            self.process.terminate()
        self.process.join()
