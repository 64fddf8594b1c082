"""The methods a run compares, and where each one's artefact lives in the run dir.

``METHODS`` is the one table of learned methods (name -> label, artefact, kind); every expert of the run is a method
too, named ``expert:<name>``. Evaluation, export, the report and verification read this table.

Example:
    >>> METHODS.label("kappa_star"), METHODS["A_W"].extra["path"]
    ('κ*', 'mix/best.pt')
"""

from __future__ import annotations

import logging
from pathlib import Path

from torch import nn

from cocktail.config import Stage
from cocktail.io import ArtefactError, load_json
from cocktail.layout import RunDir
from cocktail.nets import MLPController
from cocktail.registry import Registry
from cocktail.systems import PlantModel

log = logging.getLogger(__name__)
EXPERT_PREFIX = "expert:"

METHODS = Registry("method")
METHODS.register("A_S", None, label="A_S", path="switch/best.pt", kind="mixture",
                 doc="switching: PPO picks one expert per step")
METHODS.register("A_W", None, label="A_W", path="mix/best.pt", kind="mixture",
                 doc="adaptive mixing: PPO weights the experts per step")
METHODS.register("A_W_grad", None, label="A_W∇", path="mix/gradient.pt", kind="mixture",
                 doc="the same mixture of the same experts, its weights network trained by gradient through the "
                 "closed loop from A_W (differentiable plants)")
METHODS.register("kappa_D", None, label="κ_D", path="distill/kappa_D.pt", kind="network",
                 doc="A_W distilled with plain MSE")
METHODS.register("kappa_star", None, label="κ*", path="distill/kappa_star.pt", kind="network",
                 refined="refine/kappa_star.pt", doc="A_W distilled robustly (the paper's kappa*), then refined "
                 "through the closed loop where that is better on validation")
METHODS.register("direct", None, label="direct", path="direct/direct.pt", kind="network",
                 doc="baseline without experts: the student trained from scratch through the closed loop")


def label(name: str) -> str:
    """How tables print a method: its registered label, or the expert's name."""
    return METHODS.label(name) if name in METHODS else name.removeprefix(EXPERT_PREFIX)


def order(names) -> list[str]:
    """Experts first (in the run's order), then the learned methods in registry order."""
    names = list(names)
    return [n for n in names if n.startswith(EXPERT_PREFIX)] + [n for n in METHODS if n in names]


def artefact(run_dir: Path, name: str) -> Path:
    """The method's controller file in ``run_dir`` (kappa*: the refined one, where refinement was accepted)."""
    extra = METHODS[name].extra
    refined = run_dir / extra["refined"] if "refined" in extra else None
    return refined if refined is not None and refined.is_file() else run_dir / extra["path"]


def teacher_path(run_dir: Path) -> Path:
    """The distillation's teacher: A_W or A_W∇, whichever the mix stage chose (``mix/card.json``)."""
    card = RunDir(run_dir).card(Stage.mix)
    return artefact(run_dir, load_json(card).get("teacher", "A_W") if card.is_file() else "A_W")


def selections(run_dir: Path) -> dict[str, str]:
    """Which candidate each selecting stage returned (e.g. A_W: "ppo", "expert:lqr" or "A_S")."""
    cards = {"A_W": RunDir(run_dir).card(Stage.mix), "kappa_star": RunDir(run_dir).card(Stage.refine)}
    out = {m: load_json(p)["selected"] for m, p in cards.items() if p.is_file() and "selected" in load_json(p)}
    if cards["A_W"].is_file() and "teacher" in load_json(cards["A_W"]):  # A_W or A_W∇: what the students learned from
        out["teacher"] = load_json(cards["A_W"])["teacher"]
    strength = (robust_tradeoff(run_dir) or {}).get("strength")
    if strength is not None:
        out["robust_strength"] = f"{strength:g}" if strength else ("0 (kappa_D's weights: none kept the teacher's "
                                                                   "safety and kappa_D's robustness)")
    return out


def robust_tradeoff(run_dir: Path) -> dict | None:
    """What each robust distillation strength gave on validation (S_r, e, worst S_r under attack per budget), the
    teacher's S_r and kappa_D's worst case, and the strength kept (``distill/kappa_star.json``); None before it ran."""
    card = RunDir(run_dir).student_card("kappa_star")
    return load_json(card)["training"].get("robustness") if card.is_file() else None


_reported_missing: set[Path] = set()  # once per run, not once per stage


def skipped_on_purpose(run_dir: Path, name: str) -> bool:
    """Whether the stage that makes the method (its artefact's directory) finished by skipping it (A_S with one
    expert; A_W∇, refine and direct on a plant without gradients): nothing is missing then."""
    done = RunDir(run_dir).marker(Stage(Path(METHODS[name].extra["path"]).parts[0]))
    try:
        record = load_json(done) if done.is_file() else {}
        return "skipped" in record or "skipped" in record.get(name, {})
    except ArtefactError:
        return False


def load_methods(experts: nn.ModuleDict, plant: PlantModel, run_dir: Path,
                 report_missing: bool = True) -> dict[str, nn.Module]:
    """Each expert alone, then every learned method whose artefact exists in ``run_dir`` (a missing one is reported
    once per process; the side lane, which loads them too, passes ``report_missing=False``)."""
    from cocktail.ppo import load_policy  # here: PPO's module imports TorchRL's losses, which verification never needs

    methods: dict[str, nn.Module] = {f"{EXPERT_PREFIX}{name}": e for name, e in experts.items()}
    for name in METHODS:
        path = artefact(run_dir, name)
        if not path.is_file():
            if report_missing and path not in _reported_missing and not skipped_on_purpose(run_dir, name):
                _reported_missing.add(path)
                log.warning("%s not found (%s); skipped", name, path)
            continue
        mixture = METHODS[name].extra["kind"] == "mixture"
        methods[name] = load_policy(path, experts, plant) if mixture else MLPController.load(path)
    return methods
