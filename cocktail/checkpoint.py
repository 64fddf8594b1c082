"""Seeding and training checkpoints, shared by every training stage (PPO, DDPG, distillation, refinement).

* :func:`seeded`: run a block with the global torch RNG seeded, restoring the caller's RNG afterwards, so a library
  function never leaves the global RNG changed behind the caller's back.
* :class:`Checkpoint`: an atomic ``.pt`` of a training state plus the RNG states it needs to continue exactly.
* :func:`save_buffer` / :func:`load_buffer`: a TorchRL replay buffer as one tensors-only file (its ``state_dict``;
  TorchRL's own ``dumps`` writes a pickle, which would run code when a run dir someone sent is opened).
* :class:`HeldLog`: scalars held back until the training state they describe is checkpointed, so that a resumed
  training logs every step once (TensorBoard shows no repeated, out-of-order steps).

Example:
    >>> import torch, tempfile, pathlib
    >>> ckpt = Checkpoint(pathlib.Path(tempfile.mkdtemp()) / "state.pt", kind="demo")
    >>> g = torch.Generator().manual_seed(0)
    >>> ckpt.save({"step": 3}, generators={"plant": g})
    >>> _ = torch.rand(1, generator=g)
    >>> ckpt.load(generators={"plant": g})["step"]
    3
"""

from __future__ import annotations

import contextlib
from pathlib import Path
from typing import Iterator

import torch

from cocktail.io import ArtefactError, load_torch, save_torch


@contextlib.contextmanager
def seeded(seed: int) -> Iterator[None]:
    """``torch.manual_seed(seed)`` inside the block only (``torch.random.fork_rng``)."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(int(seed))
        yield


class Checkpoint:
    """A training state at ``path`` (``kind`` names what it is), saved with the global torch RNG and any generators."""

    def __init__(self, path: Path, kind: str):
        self.path, self.kind = Path(path), kind

    def exists(self) -> bool:
        return self.path.is_file()

    def save(self, state: dict, generators: dict[str, torch.Generator] | None = None) -> None:
        rng = {name: g.get_state() for name, g in (generators or {}).items()}
        save_torch({"kind": self.kind, "state": state, "torch_rng": torch.get_rng_state(), "generators": rng},
                   self.path)

    def load(self, generators: dict[str, torch.Generator] | None = None) -> dict:
        """The saved state; the global RNG and the given generators are set back to where they were."""
        ckpt = load_torch(self.path, kind=self.kind)
        torch.set_rng_state(ckpt["torch_rng"])
        for name, g in (generators or {}).items():
            g.set_state(ckpt["generators"][name])
        return ckpt["state"]

    def clear(self) -> None:
        self.path.unlink(missing_ok=True)


BUFFER_KIND = "replay_buffer"


def save_buffer(buffer, path: Path) -> Path:
    """Write a ``ReplayBuffer`` over a ``LazyTensorStorage`` atomically: its storage, writer and sampler state."""
    return save_torch({"kind": BUFFER_KIND, "capacity": buffer.storage.max_size, "state": buffer.state_dict()}, path)


def load_buffer(path: Path, batch_size: int):
    """The buffer :func:`save_buffer` wrote, read with ``weights_only=True`` (a broken file is named)."""
    from torchrl.data import LazyTensorStorage, ReplayBuffer

    saved = load_torch(path, kind=BUFFER_KIND)
    buffer = ReplayBuffer(storage=LazyTensorStorage(int(saved["capacity"])), batch_size=batch_size)
    try:
        buffer.load_state_dict(saved["state"])
    except Exception as e:
        raise ArtefactError(f"replay buffer {path} is corrupt ({type(e).__name__}: {e}); delete it and re-run the "
                            "stage that writes it") from None
    return buffer


class HeldLog:
    """A TorchRL logger's ``log_scalar``, held until :meth:`flush` (call it right after each checkpoint and at the
    end): whatever a killed run logged after its last checkpoint is redone, and so logged, by the resumed run alone.

    Example:
        >>> class Print:
        ...     def log_scalar(self, name, value, step): print(name, value, step)
        >>> held = HeldLog(Print())
        >>> held.log_scalar("loss", 0.5, step=1)
        >>> held.flush()
        loss 0.5 1
    """

    def __init__(self, logger):
        self.logger, self.pending = logger, []

    def log_scalar(self, name: str, value: float, step: int) -> None:
        if self.logger is not None:
            self.pending.append((name, value, step))

    def flush(self) -> None:
        for name, value, step in self.pending:
            self.logger.log_scalar(name, value, step=step)
        self.pending.clear()
        if hasattr(self.logger, "flush"):  # onto disk with the checkpoint, or a kill would lose what it holds
            self.logger.flush()
