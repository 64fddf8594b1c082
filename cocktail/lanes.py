"""A second process for independent work (``parallel=true``), so that one run uses both cores.

The pipeline (:func:`cocktail.stages.run`) gives it three jobs. A_S (``switch``) and the ``direct`` baseline need
nothing the chain ``mix -> distill -> refine`` makes, so they run beside the chain; the main process waits for them
only where it needs them (A_S when A_W is selected, ``direct`` before ``evaluate``). After them the lane trains the
refine candidates it claims first (where there are several, :func:`cocktail.refine.refine_some`), then evaluates
every method but kappa* while ``refine`` runs (in a resumed run, ``evaluate`` splits the methods between two
processes instead). The two processes share such pieces of work through a :class:`WorkShare`. Every stage and
every method's evaluation seeds its own randomness, so the results are those of one process (``tests/test_sweeps.py``
compares them).

The lane writes its markers and artefacts into the run dir like the main process, and logs to the run's
``main.log``. It dies with the main process (Linux ``PR_SET_PDEATHSIG``), so a killed run leaves no orphan behind,
and a restart resumes both lanes from their markers and checkpoints. Elsewhere the pipeline runs in one process.
"""

from __future__ import annotations

import contextlib
import ctypes
import logging
import multiprocessing
import os
import shutil
import signal
import sys
import time
from pathlib import Path
from typing import Callable

from cocktail.io import ArtefactError

log = logging.getLogger("cocktail")

PR_SET_PDEATHSIG = 1


STANDARD_START_METHODS = (None, "fork", "spawn", "forkserver")


def unavailable() -> str | None:
    """Why this process cannot start a side lane, or None: it needs Linux (to tie its life to the main process), a
    second core, and a process that may start children the standard way. A launcher's worker (joblib's loky) sets a
    start method of its own, which a spawned child cannot take: it would die before its first line."""
    method = multiprocessing.get_start_method(allow_none=True)
    if sys.platform != "linux":
        return f"a side lane needs Linux, not {sys.platform}"
    if (multiprocessing.cpu_count() or 1) < 2:
        return "one core"
    if method not in STANDARD_START_METHODS:
        return f"this process runs under the {method!r} start method (a launcher's worker), which a child cannot take"
    if multiprocessing.current_process().daemon:
        return "this process is a daemon (a launcher's worker), which may not start children"
    return None


_told = False


def available() -> bool:
    """Whether a side lane can start here; the first time it cannot, says why (``parallel=true`` then runs in one
    process)."""
    global _told
    reason = unavailable()
    if reason is not None and not _told:
        log.info("parallel=true, but one process: %s", reason)
        _told = True
    return reason is None


def _die_with(parent: int) -> None:
    ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL)
    if os.getppid() != parent:  # the main process died before the line above
        os._exit(1)


def _lane_main(target: Callable, args: tuple, label: str, log_file: Path, parent: int) -> None:
    _die_with(parent)
    # SIGINT is how the main process asks the lane to stop (:meth:`SideLane.close`); Python leaves it ignored in a
    # child started from a process that ignores it (a background shell job, nohup, pytest-xdist's workers)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    handler = logging.FileHandler(log_file)
    handler.setFormatter(logging.Formatter("[%(asctime)s][%(name)s][%(levelname)s] - (side lane) %(message)s"))
    logging.basicConfig(level=logging.INFO, handlers=[handler])
    try:
        target(*args)
    except KeyboardInterrupt:  # Ctrl-C, or the main process stopping the lane: not a failure of the lane
        log.info("side lane: %s interrupted", label)
        sys.exit(130)
    except BaseException:
        log.exception("side lane: %s failed", label)
        sys.exit(1)


@contextlib.contextmanager
def _stderr_to(path: Path):
    """This process's stderr (file descriptor 2) appends to ``path`` while inside; a child started then keeps it."""
    sys.stderr.flush()
    target, saved = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o666), os.dup(2)
    try:
        os.dup2(target, 2)
        yield
    finally:
        sys.stderr.flush()
        os.dup2(saved, 2)
        os.close(saved)
        os.close(target)


class SideLane:
    """``target(*args)`` in a second process, which logs to ``log_file``; :meth:`wait_for` blocks until a file the
    target writes is there (a stage's marker, a partial result)."""

    def __init__(self, target: Callable, args: tuple, label: str, log_file: Path):
        self.label, self.log_file = label, log_file
        self.process = multiprocessing.get_context("spawn").Process(
            target=_lane_main, args=(target, args, label, log_file, os.getpid()), daemon=True)
        with _stderr_to(log_file):  # a lane that dies before its logging starts leaves its traceback in the log too
            self.process.start()
        log.info("side lane: %s in a second process (pid %d)", label, self.process.pid)

    def wait_for(self, path: Path, what: str) -> None:
        waited = time.perf_counter()
        while not path.is_file():
            if not self.process.is_alive() and not path.is_file():
                raise ArtefactError(f"the side lane ({self.label}) stopped (exit code {self.process.exitcode}) "
                                    f"before {what} was done; its error is in {self.log_file}")
            time.sleep(0.2)
        if time.perf_counter() - waited > 1:
            log.info("%s: waited %.0f s for the side lane", what, time.perf_counter() - waited)

    def close(self) -> None:
        """Stop the lane if it still runs (the main process failed or was interrupted), else reap it. It is asked to
        stop as Ctrl-C would (SIGINT), so that it exits through its own clean-up; a lane killed outright leaves its
        semaphores to the resource tracker, which then warns of "leaked semaphore objects"."""
        if self.process.is_alive():
            os.kill(self.process.pid, signal.SIGINT)
            self.process.join(timeout=10)
        if self.process.is_alive():
            self.process.terminate()
        self.process.join()


class WorkShare:
    """How the two processes share a stage's independent pieces of work (an evaluate stage's methods, refine's
    candidates): each takes the next piece no one has claimed, by an exclusive create of ``<directory>/claims/<name>``
    holding who took it, and leaves its result in ``<directory>/<results>/``. So the two finish together, whatever
    each was busy with when it started.

    Example:
        >>> import tempfile
        >>> share = WorkShare(Path(tempfile.mkdtemp()), "entries")
        >>> share.claim("kappa_D", "main process"), share.claim("kappa_D", "side lane"), share.by("kappa_D")
        (True, False, 'main process')
    """

    def __init__(self, directory: Path, results: str):
        self.claims, self.results = Path(directory) / "claims", Path(directory) / results

    def clear(self) -> None:
        """Forget an interrupted run's claims and results: they must not be read as this one's."""
        shutil.rmtree(self.claims, ignore_errors=True)
        shutil.rmtree(self.results, ignore_errors=True)

    def claim(self, name: str, who: str) -> bool:
        """Whether ``who`` gets ``name`` (no one had it)."""
        self.claims.mkdir(parents=True, exist_ok=True)
        try:
            with open(self.claims / file_name(name), "x") as f:
                f.write(who)
        except FileExistsError:
            return False
        return True

    def result(self, name: str, suffix: str = ".json") -> Path:
        return self.results / f"{file_name(name)}{suffix}"

    def by(self, name: str) -> str | None:
        """Who claimed ``name`` (None: no one yet)."""
        path = self.claims / file_name(name)
        return path.read_text() if path.is_file() else None


def file_name(name: str) -> str:
    return name.replace(":", "_")  # expert:lqr -> expert_lqr, as the exported controllers


SIDE = "side lane"  # who claims the pieces the second process takes
MAIN = "main process"

