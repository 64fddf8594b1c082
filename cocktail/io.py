"""Artefact I/O: every write is atomic (temp file + rename), every read names the file it failed on."""

from __future__ import annotations

import contextlib
import json
import math
import os
import tempfile
from pathlib import Path
from typing import Any

UMASK = os.umask(0)  # read once (os.umask can only be read by setting it), and set back at once
os.umask(UMASK)


class ArtefactError(RuntimeError):
    """A checkpoint or artefact that is missing, truncated or not what it claims to be."""


@contextlib.contextmanager
def exclusive(run_dir: str | Path):
    """Hold ``run_dir`` for this process alone: a second process is refused, naming the holder's PID.

    The lock is ``fcntl.flock`` on ``run_dir/.lock``: the OS releases it when the holder exits, killed or not, so a
    killed run resumes with no stale lock to remove (where ``fcntl`` is missing, as on Windows, nothing is locked).
    """
    try:
        import fcntl
    except ImportError:
        yield
        return
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    fd = os.open(run_dir / ".lock", os.O_RDWR | os.O_CREAT, 0o666 & ~UMASK)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "unknown"
            raise ArtefactError(f"{run_dir} is in use by process {holder} (one process per run dir): wait for it, "
                                "stop it, or choose another hydra.run.dir") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        yield
    finally:
        os.close(fd)


def _atomic(path: Path, write) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fchmod(f.fileno(), 0o666 & ~UMASK)  # mkstemp makes 0600: give the file the mode open() would
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def save_torch(obj: Any, path: str | Path) -> Path:
    import torch  # here: the command line's error handling imports this module, and needs no torch

    return _atomic(Path(path), lambda f: torch.save(obj, f))


def json_safe(obj: Any) -> Any:
    """NaN and infinities become null, so every JSON we write is standard JSON."""
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    return obj


def save_json(obj: Any, path: str | Path) -> Path:
    text = json.dumps(json_safe(obj), indent=2, allow_nan=False) + "\n"
    return _atomic(Path(path), lambda f: f.write(text.encode()))


def save_bytes(data: bytes, path: str | Path) -> Path:
    return _atomic(Path(path), lambda f: f.write(data))


def load_torch(path: str | Path, *, kind: str | None = None) -> dict:
    """Load a checkpoint written by :func:`save_torch`; ``kind`` must match its ``"kind"`` entry."""
    import torch

    path = Path(path)
    if not path.is_file():
        raise ArtefactError(f"checkpoint not found: {path}")
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises several types for truncated/corrupt files
        first = str(e).strip().splitlines()[0] if str(e).strip() else ""
        raise ArtefactError(f"checkpoint {path} is corrupt or truncated ({type(e).__name__}: {first}); delete it "
                            "and re-run the stage that writes it (or the run with fresh=true)") from None
    if not isinstance(obj, dict) or (kind is not None and obj.get("kind") != kind):
        found = obj.get("kind") if isinstance(obj, dict) else type(obj).__name__
        raise ArtefactError(f"checkpoint {path} is not a {kind!r} checkpoint (found {found!r})")
    return obj


def load_json(path: str | Path) -> Any:
    path = Path(path)
    if not path.is_file():
        raise ArtefactError(f"file not found: {path}")
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ArtefactError(f"{path} is corrupt or truncated: {e}") from e
