"""How the stages are scheduled: the pipeline's order, resuming a run dir (markers, the settings it was made with),
and the second process (``parallel=true``) that runs the side lane's stages beside the main chain.

``stage=all`` runs :func:`pipeline`'s list; a finished stage leaves ``stages/<stage>.json``, so re-running
``stage=all`` into the same run dir skips it, and a training stage continues from its checkpoint. A stage named
explicitly (``stage=mix``) always starts afresh, and may change only settings no earlier finished stage read (each
marker records what its stage read: :mod:`cocktail.reads`); the later stages' markers are dropped, since their
artefacts came from what this stage replaces. ``stages/config.json`` is always the settings the run dir's
artefacts were made with.
"""

from __future__ import annotations

import logging
import shutil
import time
from pathlib import Path

import torch
from omegaconf import DictConfig, OmegaConf

from cocktail.config import (
    AttackConfig,
    Config,
    ConfigError,
    ExpertConfig,
    Stage,
    SystemConfig,
    register,
    scale_training,
    to_container,
)
from cocktail.context import EARLY_EVALUATION, READS, SIDE_LANE, STAGES, WALL, Context, marker, reads, summary
from cocktail.evaluate import EvaluationShare
from cocktail.experts import build_expert
from cocktail.io import exclusive, json_safe, load_json, save_json
from cocktail.lanes import SideLane
from cocktail.lanes import available as lanes_available
from cocktail.layout import RunDir
from cocktail.reads import ReadLog, changed, current, shown
from cocktail.refine import CandidateShare, refine_some
from cocktail.report.tables import attacked_rates, certified_rates, markdown
from cocktail.stages import evaluate_some  # also declares the stages (STAGES)
from cocktail.systems import make_plant
from cocktail.validate import validate

log = logging.getLogger("cocktail")


def pipeline(cfg: DictConfig) -> list[Stage]:
    stages = [Stage.plant] + ([Stage.experts] if cfg.experts.retrain else [])
    # A_S first: it is one of the special cases A_W is selected against
    return stages + [Stage.switch, Stage.mix, Stage.distill, Stage.refine, Stage.direct, Stage.evaluate, Stage.export,
                     Stage.verify, Stage.report]


def _flat(tree, prefix: str = "") -> dict:
    if not isinstance(tree, dict):
        return {prefix: tree}
    return {k: v for key, sub in tree.items() for k, v in _flat(sub, f"{prefix}{key}.").items()} if tree else {
        prefix: tree}


# how a run is carried out, not what it makes: these may change between any two runs of a run dir
HOW = ("stage", "num_threads", "parallel", "fresh", "experts.retrain", "experts.install_dir")


def fingerprint(cfg: DictConfig) -> dict:
    """The settings a run dir's artefacts depend on: the whole config but the stage, threads, the second process,
    the restart flag and whether the experts stage is part of the pipeline."""
    return json_safe({k.rstrip("."): v for k, v in _flat(to_container(cfg)).items()  # as config.json holds them
                      if not k.rstrip(".").startswith(HOW)})


def schema_defaults(names: dict[str, list[str]]) -> dict:
    """Every setting of the schema with its default, flattened as :func:`fingerprint`; ``names``: the experts and
    attacks (group -> entries) whose own settings to include."""
    tree = OmegaConf.to_container(OmegaConf.structured(Config(system=SystemConfig())))
    for group, schema in (("expert", ExpertConfig), ("attack", AttackConfig)):
        tree[group] = {name: OmegaConf.to_container(OmegaConf.structured(schema)) for name in names.get(group, [])}
    return json_safe({k.rstrip("."): v for k, v in _flat(tree).items()})


ORDER = list(Stage)[1:]  # plant ... report


def read_and_changed(cfg: DictConfig, run_dir: Path, stages: list[Stage]) -> dict[Stage, list[str]]:
    """For each finished stage of ``stages``, the settings it read (its marker's record) that ``cfg`` gives another
    value; a marker that recorded no reads (written before they were) counts as having read every setting."""
    out = {}
    for stage in stages:
        if not marker(run_dir, stage).is_file():
            continue
        recorded = reads(run_dir, stage)
        keys = changed(recorded, cfg) if recorded is not None else differing(cfg, run_dir)
        keys = [k for k in keys if not k.startswith(HOW)]
        if keys:
            out[stage] = keys
    return out


def differing(cfg: DictConfig, run_dir: Path) -> list[str]:
    """The settings in which ``cfg`` differs from ``stages/config.json`` (the run dir's), the likeliest mistakes
    first; a setting added to the schema since the run dir was made counts as the same if it keeps its default."""
    path = RunDir(run_dir).config
    if not path.is_file():
        return []
    before, now = load_json(path), fingerprint(cfg)
    new = schema_defaults({group: list(cfg[group]) for group in ("expert", "attack")})
    first = ("system.name", "seed")  # the differences a user most likely made by mistake, named first
    return sorted((k for k in set(before) | set(now) if before.get(k) != now.get(k)
                   and not (k not in before and k in new and new[k] == now.get(k))),
                  key=lambda k: (k not in first, first.index(k) if k in first else 0, k))


def _listed(pairs: list[str]) -> str:
    return ", ".join(pairs[:8]) + (f" and {len(pairs) - 8} more" if len(pairs) > 8 else "")


def check_resumable(cfg: DictConfig, run_dir: Path) -> None:
    """Refuse to resume a run dir under another config, naming the settings that differ. ``stage=all`` resumes
    under the run dir's own settings only; a stage named explicitly may change any setting that no earlier finished
    stage read (derived from what each read, :mod:`cocktail.reads`), and is refused naming the stage that did."""
    if cfg.fresh:  # markers, results and curves only: the other artefacts are overwritten as their stages rerun
        paths = RunDir(run_dir)
        shutil.rmtree(paths.config.parent, ignore_errors=True)
        shutil.rmtree(paths.tensorboard(), ignore_errors=True)
        for stale in paths.results_files:  # a fresh run that fails must not show the old run's results
            stale.unlink(missing_ok=True)
        return
    requested = Stage(cfg.stage)
    if requested is not Stage.all:
        read = read_and_changed(cfg, run_dir, ORDER[:ORDER.index(requested)])
        if read:
            stage, keys = next(iter(read.items()))
            raise ConfigError(f"stage={requested.value} would mix settings in {run_dir}: stage {stage.value} read "
                              f"{_listed([_change(cfg, run_dir, stage, k) for k in keys])}; run it with those, run "
                              f"stage={stage.value} first, choose another hydra.run.dir, or start afresh with fresh=true")
        return
    keys = differing(cfg, run_dir)
    if keys:
        before, now = load_json(RunDir(run_dir).config), fingerprint(cfg)
        read = read_and_changed(cfg, run_dir, ORDER)
        since = next(iter(read), None) or next((s for s in pipeline(cfg) if not marker(run_dir, s).is_file()),
                                              Stage.plant)
        raise ConfigError(f"{run_dir} holds a run made with other settings: "
                          f"{_listed([f'{k} ({before.get(k)!r} -> {now.get(k)!r})' for k in keys])}; resume it with "
                          f"its own settings, run stage={since.value} (the first stage they concern) with these ones "
                          "first, choose another hydra.run.dir, or start it afresh with fresh=true")


def _change(cfg: DictConfig, run_dir: Path, stage: Stage, key: str) -> str:
    """``key (was -> now)`` for a setting ``stage`` read."""
    recorded = reads(run_dir, stage)
    if recorded is None:  # an old marker: the run dir's config.json holds the value
        return f"{key} ({load_json(RunDir(run_dir).config).get(key)!r} -> {fingerprint(cfg).get(key)!r})"
    return f"{key} ({shown(recorded[key])} -> {shown(current(cfg, key))})"


def drop_later_markers(run_dir: Path, stage: Stage) -> None:
    """A stage run on its own replaces what the later stages were made from: they run again in the next stage=all,
    their old curves gone (the stage's own go when it starts: :class:`cocktail.context.StageLog`)."""
    for later in ORDER[ORDER.index(stage) + 1:]:
        marker(run_dir, later).unlink(missing_ok=True)
        shutil.rmtree(RunDir(run_dir).tensorboard(later), ignore_errors=True)


def check_experts(cfg: DictConfig, run_dir: Path) -> None:
    """Every expert loads and fits the plant before any stage runs (a missing or wrong-size file would otherwise stop
    the run only after the plant and switch stages); those the experts stage is about to train are checked then."""
    if Stage(cfg.stage) in (Stage.plant, Stage.verify):  # neither reads the experts
        return
    training = cfg.experts.retrain or Stage(cfg.stage) is Stage.experts
    plant = make_plant(cfg.system, cfg.reward)
    for name, expert in cfg.expert.items():
        if not (training and expert.train is not None):
            build_expert(name, expert, plant, run_dir)


def run(cfg: DictConfig, run_dir: Path) -> dict:
    """Run ``cfg.stage`` (or the whole pipeline) into ``run_dir``; returns each stage's summary."""
    validate(cfg)
    cfg = scale_training(cfg)
    check_experts(cfg, run_dir)
    with exclusive(run_dir):  # before anything is written: a second process on the dir is refused
        return _run_locked(cfg, run_dir)


def _run_locked(cfg: DictConfig, run_dir: Path) -> dict:
    torch.set_num_threads(cfg.num_threads)
    torch.manual_seed(cfg.seed)  # the one global seed of a run; library code seeds its own blocks (checkpoint.seeded)
    run_dir.mkdir(parents=True, exist_ok=True)
    requested = Stage(cfg.stage)
    check_resumable(cfg, run_dir)
    if requested is not Stage.all:
        drop_later_markers(run_dir, requested)
    save_json(fingerprint(cfg), RunDir(run_dir).config)
    ctx = Context(cfg, run_dir, resume=requested is Stage.all and not cfg.fresh)
    stages = pipeline(cfg) if requested is Stage.all else [requested]
    side = [s for s in stages if s in SIDE_LANE and not marker(run_dir, s).is_file()]
    if not (requested is Stage.all and cfg.parallel and lanes_available() and side):
        side = []
    try:
        out = run_stages(ctx, stages, reuse=requested is Stage.all, side=side)
    finally:
        if ctx.lane is not None:
            ctx.lane.close()
        if ctx.logger is not None:
            ctx.logger.close()
    if RunDir(run_dir).results.is_file() and Stage.evaluate.value in out:
        print(markdown(load_json(RunDir(run_dir).results), tables=("I", "II"), certified=certified_rates(run_dir),
                       certified_attacked=attacked_rates(run_dir)))
    return out


class UndeclaredRead(RuntimeError):
    """A stage read a setting outside its declaration: a bug in the stage, which resuming would not see."""


def run_stages(ctx: Context, stages: list[Stage], reuse: bool, side: list[Stage] = ()) -> dict:
    """Run ``stages`` in order, each leaving its marker; ``reuse``: a stage whose marker is there is skipped. The
    ``side`` stages go to a second process, started where the first of them would run (after the experts)."""
    out = {}
    for stage in stages:
        if stage in side:
            if ctx.lane is None:
                evaluates, refines = (s in stages and not (reuse and marker(ctx.run_dir, s).is_file())
                                      for s in (Stage.evaluate, Stage.refine))
                if evaluates:
                    EvaluationShare(ctx.run_dir).clear()  # an interrupted run's
                if refines:
                    CandidateShare(ctx.run_dir).clear()
                label = ", ".join(s.value for s in side) + (", then refine (the candidates it claims)" if refines
                                                            else "") + (", then evaluate (every method but kappa* it "
                                                                        "claims)" if evaluates else "")
                ctx.lane = SideLane(side_lane, (ctx.cfg, ctx.run_dir, list(side), evaluates, refines), label,
                                    ctx.paths.log)
                ctx.lane_stages, ctx.lane_evaluates, ctx.lane_refines = tuple(side), evaluates, refines
            continue
        done = marker(ctx.run_dir, stage)
        if reuse and done.is_file():
            out[stage.value] = summary(ctx.run_dir, stage)
            log.info("%s: finished in an earlier run, reused (%s)", stage.value, done)
            continue
        # inside stage=all a stage resumes its own partial work (checkpoints); a stage named explicitly starts afresh
        ctx.log_for(stage, afresh=not reuse)
        start = time.perf_counter()
        with ReadLog(ctx.cfg) as read:
            out[stage.value] = STAGES[stage].run(ctx)
        save_json({**out[stage.value], READS: read.values, WALL: time.perf_counter() - start}, done)
        undeclared = STAGES[stage].undeclared(read.values)
        if undeclared:  # what it made is kept (its marker is written): a re-run goes on from there
            raise UndeclaredRead(f"stage {stage.value} read settings it does not declare: {_listed(undeclared)}; "
                                 "add them to the reads of its @stage declaration")
    for stage in side:
        ctx.wait_for(stage)
        out[stage.value] = summary(ctx.run_dir, stage)
    return out


def side_lane(cfg: DictConfig, run_dir: Path, stages: list[Stage], evaluates: bool, refines: bool = False) -> None:
    """The side lane's process (:mod:`cocktail.lanes`): its own context, the same stages and markers; then, with
    ``refines``, once the main process has finished distill, the refine candidates it claims first; then, with
    ``evaluates``, once the main process has finished mix and distill, the evaluation of every method but kappa*."""
    register()  # the config's resolvers (``${cocktail.zoo:}``), which a new process has not registered yet
    torch.set_num_threads(cfg.num_threads)
    torch.manual_seed(cfg.seed)
    ctx = Context(cfg, run_dir, resume=not cfg.fresh)
    run_stages(ctx, stages, reuse=True)
    if refines:
        refine_some(ctx)
    if evaluates:
        ctx.wait_for_main(*EARLY_EVALUATION["after"])
        ctx.log_for(Stage.evaluate, afresh=False)
        evaluate_some(cfg, run_dir, ctx=ctx)
    if ctx.logger is not None:
        ctx.logger.close()
