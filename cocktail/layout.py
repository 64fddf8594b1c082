"""The run dir's layout: where every artefact that more than one module reads or writes lives, in one place.

Each stage keeps its own files in its own directory (:meth:`RunDir.of`: ``mix/``, ``distill/``, ...), declares what
it writes beside its code (:func:`cocktail.context.stage`), and reaches what others wrote through the names here.
The methods' controller files are :data:`cocktail.methods.METHODS`' ``path`` entries.

Example:
    >>> from cocktail.config import Stage
    >>> run = RunDir(Path("outputs/run"))
    >>> run.marker(Stage.mix).as_posix(), run.card(Stage.mix).as_posix(), run.figure("mix_weights").as_posix()
    ('outputs/run/stages/mix.json', 'outputs/run/mix/card.json', 'outputs/run/figures/mix_weights.png')
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from cocktail.config import Stage

# what the scheduler itself keeps in a run dir beside the stages' artefacts: the markers, the curves, the lock
# (cocktail.io.exclusive), the log; Hydra adds .hydra/
SCHEDULER_FILES = ("stages/*", "tensorboard/*", ".lock", "main.log", ".hydra/*")


@dataclass(frozen=True)
class RunDir:
    root: Path

    def of(self, stage: Stage) -> Path:
        """The directory of the stage's own files."""
        return self.root / stage.value

    def card(self, stage: Stage) -> Path:
        """A training stage's card: what it trained, how, and what it selected."""
        return self.of(stage) / "card.json"

    def marker(self, stage: Stage) -> Path:
        """``stages/<stage>.json``: the stage finished (its summary, and the settings it read)."""
        return self.root / "stages" / f"{stage.value}.json"

    @property
    def config(self) -> Path:
        """The settings the run dir's artefacts were made with (:func:`cocktail.schedule.fingerprint`)."""
        return self.root / "stages" / "config.json"

    def tensorboard(self, stage: Stage | None = None) -> Path:
        return self.root / "tensorboard" / (stage.value if stage is not None else "")

    @property
    def log(self) -> Path:
        """The run's log (Hydra's job log), which a side lane's process appends to."""
        return self.root / "main.log"

    @property
    def results(self) -> Path:
        return self.root / "results.json"

    @property
    def report(self) -> Path:
        return self.root / "results.md"

    @property
    def verification(self) -> Path:
        return self.root / "verification.json"

    @property
    def evaluation_states(self) -> Path:
        return self.root / "evaluation_states.pt"

    @property
    def controllers(self) -> Path:
        """The exported controllers (``.onnx``, ``.pt`` and, for networks, POLAR's text format)."""
        return self.root / "controllers"

    @property
    def saveable(self) -> Path:
        """Proofs of which initial states no controller saves, shared by the closed-loop trainers."""
        return self.root / "saveable"

    @property
    def figures(self) -> Path:
        return self.root / "figures"

    def figure(self, name: str, suffix: str = ".png") -> Path:
        return self.figures / f"{name}{suffix}"

    def expert(self, name: str) -> Path:
        """An expert this run trained (``stage=experts``)."""
        return self.of(Stage.experts) / f"{name}.pt"

    @property
    def verifications(self) -> list[Path]:
        """The pipeline's ``verification.json``, then those of ``python -m cocktail.verify`` runs into the run dir, one
        per controller (``certified/<method>/verification.json``)."""
        return [self.verification, *sorted(self.root.glob("certified/*/verification.json"))]

    def student_card(self, method: str) -> Path:
        """A distilled student's card (``kappa_D``, ``kappa_star``): how it was trained, what it scored on validation
        and, for kappa*, the robust strength's trade-off and kappa_D's worst cases under attack."""
        return self.of(Stage.distill) / f"{method}.json"

    def teacher_pairs(self) -> Path:
        """The distillation's replay buffer of (state, teacher control) pairs, which refine also samples."""
        return self.of(Stage.distill) / "buffer.pt"

    @property
    def results_files(self) -> tuple[Path, ...]:
        """What a run dir reports, written by its last stages: a fresh run that fails must not show the old ones."""
        return self.results, self.report, self.verification
