"""The pipeline's stages: each reads what earlier stages wrote into the run dir and writes its own artefacts.

Stages are the only code that reads the root config: they hand library code its own section (``cfg.distill``,
``cfg.mix``, ...), a plant and the states to select on. When and in which process each runs is
:mod:`cocktail.schedule`'s business.
"""

from __future__ import annotations

import copy
import logging
import shutil
import time
from dataclasses import asdict
from pathlib import Path

import torch
from omegaconf import DictConfig, OmegaConf
from torch import nn

from cocktail.attacks import configured
from cocktail.checkpoint import load_buffer, save_buffer
from cocktail.closed_loop import NotDifferentiable, check_differentiable, saved_by, train_closed_loop
from cocktail.config import ZOO, Stage, register
from cocktail.context import EARLY_EVALUATION, SIDE_LANE, Context, stage
from cocktail.distill import collect_teacher_data, distil, robust_without_loss
from cocktail.evaluate import (
    SIDE,
    EvaluationShare,
    evaluate_claimed,
    evaluate_methods,
    evaluation_set_record,
    validation_worst,
)
from cocktail.experts.ddpg import expert_reward, save_expert, snapshot_score, train_card, train_ddpg
from cocktail.export import export_controller
from cocktail.io import ArtefactError, load_json, load_torch, save_json, save_torch
from cocktail.lanes import SideLane
from cocktail.lanes import available as lanes_available
from cocktail.machine import machine
from cocktail.methods import artefact, load_methods, robust_tradeoff, selections, teacher_path
from cocktail.metrics import brief, choose
from cocktail.mixing import MixedController
from cocktail.nets import MLPController
from cocktail.ppo import POLICY_KIND, load_policy, save_policy, single_expert_policy, train_policy
from cocktail.refine import stage_direct, stage_refine  # noqa: F401 (declared there: refine, direct)
from cocktail.verify.lipschitz import controller_spectral_product
from cocktail.verify.reach import saveable_bound
from cocktail.verify.run import verify_controllers

log = logging.getLogger("cocktail")


@stage(Stage.plant, reads=("eval",), writes=())
def stage_plant(ctx: Context) -> dict:
    """Build the plant and roll out the zero controller: a smoke check of a (new) plant."""
    m = len(ctx.cfg.system.control.low)
    summary = ctx.validation(lambda s: torch.zeros(s.shape[0], m))
    log.info("%s: zero controller on %d validation states: %s", ctx.cfg.system.name, len(ctx.validation.states),
             brief(summary))
    return summary


@stage(Stage.experts, reads=("eval", "expert", "experts"), writes=("experts/*",))
def stage_experts(ctx: Context) -> dict:
    """Train every selected expert that has a ``train`` section (DDPG) into ``run_dir/experts``."""
    cfg, results = ctx.cfg, {}
    for name, expert in cfg.expert.items():
        if expert.train is None:
            continue
        out = ctx.paths.of(Stage.experts)
        card_path = out / f"{name}.json"
        if ctx.resume and card_path.is_file():  # trained before the run was interrupted
            MLPController.load(out / f"{name}.pt")  # refuses a corrupt checkpoint, naming it
            results[name] = load_json(card_path)["evaluation"]
            log.info("expert %s: reused from %s", name, out)
            continue
        checkpoint = out / f".{name}.checkpoint"
        if not ctx.resume:
            shutil.rmtree(checkpoint, ignore_errors=True)
        train = expert.train
        if cfg.experts.max_frames is not None and train.total_frames > cfg.experts.max_frames:
            train = OmegaConf.merge(train, {"total_frames": cfg.experts.max_frames,
                                            "init_random_frames": min(train.init_random_frames,
                                                                      cfg.experts.max_frames // 2)})
            log.info("expert %s: trained for %d frames (experts.max_frames)", name, train.total_frames)
        plant = ctx.plant(train.num_envs, seed=train.seed, reward=expert_reward(cfg.reward, train))
        score = None
        if train.snapshot.safe_rate is not None:
            partner = train.snapshot.complement
            score = snapshot_score(train.snapshot, ctx.validation, partner and trained_expert(ctx, partner))
        actor, stats = train_ddpg(name, plant, train, ctx.logger, checkpoint=checkpoint, score=score)
        metrics = {**ctx.validation(actor), "lipschitz": controller_spectral_product(actor)}
        card = train_card(name, cfg, train, metrics, stats, actor)
        save_expert(actor, card, out)
        if cfg.experts.install_dir:
            save_expert(actor, card, Path(cfg.experts.install_dir))
            log.info("expert %s also written to %s", name, cfg.experts.install_dir)
        log.info("expert %s: %s (%.0f s)", name, brief(metrics), stats["wall_time_s"])
        results[name] = metrics
    return results


def trained_expert(ctx: Context, name: str) -> MLPController:
    """A DDPG expert by name: this run's retrained one if there is one, else the zoo's."""
    for directory in (ctx.paths.of(Stage.experts), ZOO / ctx.cfg.system.name):
        if (directory / f"{name}.pt").is_file():
            return MLPController.load(directory / f"{name}.pt").eval()
    raise ArtefactError(f"expert {name!r} (named as a complement) is neither trained in {ctx.paths.of(Stage.experts)} "
                        f"nor in the zoo of {ctx.cfg.system.name}: train it first, e.g. stage=experts expert=[{name}]")


def _mixing(ctx: Context, mode: str, init_weights: list[float] | None = None) -> tuple[MixedController, dict]:
    key = "mix" if mode == "weights" else "switch"
    train = ctx.cfg[key]
    plant = ctx.plant(train.num_envs)
    policy, stats = train_policy(plant, ctx.experts, mode, train, ctx.paths.of(Stage(key)), ctx.validation,
                                 seed=ctx.cfg.seed, logger=ctx.logger, resume=ctx.resume, init_weights=init_weights)
    log.info("%s: best PPO iterate on validation %s (%.0f s)", key, brief(stats["best"]), stats["wall_time_s"])
    return policy, stats


def _single_expert(ctx: Context, i: int) -> MixedController:
    """Expert i alone as a mixing policy (one-hot weights): a special case of A_W."""
    train, plant = ctx.cfg.mix, ctx.plant()
    net = single_expert_policy(i, plant.obs_dim, len(ctx.experts), train)
    return MixedController(net, ctx.experts, "weights", train.bound, plant.u_low, plant.u_high).eval()


@stage(Stage.mix, reads=("eval", "expert", "mix", "mix_gradient"), writes=("mix/*", "figures/mix_weights.png"))
def stage_mix(ctx: Context) -> dict:
    """Learn A_W with PPO into ``run_dir/mix`` (with ``mix.warm_start``, from the best single expert) and keep the
    best on validation among the PPO iterates and the special cases: each expert alone and A_S (which the side lane
    may still be training while PPO runs: it is waited for only here, at the selection)."""
    train = ctx.cfg.mix
    cases: dict[str, tuple[nn.Module, Path | None]] = {  # name -> (policy, the file it comes from)
        f"expert:{name}": (_single_expert(ctx, i), None) for i, name in enumerate(ctx.experts)}
    candidates = {name: ctx.validation(policy) for name, (policy, _) in cases.items()}
    init_weights = None
    if train.warm_start:
        best_single = choose(candidates)
        init_weights = [1.0 if n == best_single else 0.0 for n in candidates]
        log.info("mix: warm start from %s (%s)", best_single, brief(candidates[best_single]))
    ppo, stats = _mixing(ctx, "weights", init_weights)
    ctx.wait_for(Stage.switch)
    if artefact(ctx.run_dir, "A_S").is_file():
        path = artefact(ctx.run_dir, "A_S")
        cases["A_S"] = (load_policy(path, ctx.experts, ctx.plant()), path)
        candidates["A_S"] = ctx.validation(cases["A_S"][0])
    candidates["ppo"], cases["ppo"] = stats["best"], (ppo, None)
    winner = choose(candidates)  # ties keep the earlier name
    if winner != "ppo":  # a special case is better on validation: it is A_W
        policy, source = cases[winner]
        if source is not None:
            save_torch(load_torch(source, kind=POLICY_KIND), artefact(ctx.run_dir, "A_W"))
        else:
            save_policy(policy.weights_net, "weights", train, list(ctx.experts), artefact(ctx.run_dir, "A_W"),
                        candidates[winner])
    log.info("mix: A_W is %s on validation (%s)", winner, brief(candidates[winner]))
    _weight_figure(ctx, load_policy(artefact(ctx.run_dir, "A_W"), ctx.experts, ctx.plant()), winner)
    # the gradient needs weights, not A_S's choice: it starts from the chosen one among PPO's A_W and each expert alone
    start = choose({n: m for n, m in candidates.items() if n != "A_S"})
    gradient = _gradient_mixture(ctx, cases[start][0], start)
    teacher = "A_W" if "best" not in gradient else choose({"A_W": candidates[winner], "A_W_grad": gradient["best"]})
    log.info("mix: the teacher of the distillation is %s", teacher)
    save_json({"method": "A_W", "experts": list(ctx.experts), "selected": winner, "candidates": candidates,
               "teacher": teacher, "gradient": gradient, **stats, "machine": machine()}, ctx.paths.card(Stage.mix))
    return {**candidates[winner], "selected": winner, "teacher": teacher, "wall_time_s": stats["wall_time_s"],
            **({"A_W_grad": {"skipped": gradient["skipped"]}} if "skipped" in gradient else {})}


def _gradient_mixture(ctx: Context, policy: MixedController, start: str) -> dict:
    """A_W∇ (``mix_gradient``): A_W's weights network trained by gradient through the closed loop, the experts
    fixed, kept (and started) as the one selection rule says on validation; skipped, with the reason, where the
    plant or an expert gives no gradient."""
    g, plant = ctx.cfg.mix_gradient, ctx.plant()
    if not g.enabled:
        return {"skipped": "mix_gradient.enabled=false"}
    try:
        check_differentiable(plant)
        if not policy.differentiable:
            raise NotDifferentiable("an expert gives no gradient (an ONNX file)")
    except NotDifferentiable as e:
        log.info("mix: no A_W∇: %s", e)
        return {"skipped": str(e)}
    policy = copy.deepcopy(policy)  # the run's experts stay as they are: this copy's are frozen, its weights learned
    policy.experts.requires_grad_(False)
    trained, card = train_closed_loop(policy, plant, g, ctx.validation, "mix_gradient", logger=ctx.logger,
                                      checkpoint=ctx.paths.of(Stage.mix) / "gradient_checkpoint.pt", resume=ctx.resume)
    save_policy(trained.weights_net, "weights", ctx.cfg.mix, list(ctx.experts), artefact(ctx.run_dir, "A_W_grad"),
                card["best"], gradient=g)
    log.info("mix: A_W∇ from %s: %s (%s, %.0f s)", start, brief(card["best"]), card["selected"], card["wall_time_s"])
    return {**card, "start": start}


def _weight_figure(ctx: Context, a_w: MixedController, winner: str) -> None:
    """The learned weights over a 2-D slice of X0 (the other dimensions at X0's centre), one map per expert."""
    from cocktail.plots import maps, save_figure, slice_grid  # here: matplotlib's import (1 s) for the stages that draw

    plant, names = ctx.plant(), list(ctx.cfg.system.state_names)
    grid, extent = slice_grid(plant.init_low, plant.init_high)
    with torch.no_grad():
        w = a_w.weights(plant.observe(grid.reshape(-1, plant.state_dim))).reshape(*grid.shape[:2], -1)
    bound = ctx.cfg.mix.bound
    fig = maps({f"weight of {e}": w[..., i] for i, e in enumerate(ctx.experts)}, extent, names,
               f"{ctx.cfg.system.name}: A_W weights over X0 (selected: {winner})", vmin=-bound, vmax=bound)
    save_figure(fig, ctx.paths.figure("mix_weights"), ctx.logger, "mix/weights_over_X0")


@stage(Stage.switch, reads=("eval", "expert", "switch"), writes=("switch/*",))
def stage_switch(ctx: Context) -> dict:
    """Learn A_S with PPO into ``run_dir/switch`` (needs two experts or more)."""
    if len(ctx.cfg.expert) < 2:
        log.info("switch: A_S needs at least two experts to choose from; skipped")
        return {"skipped": "fewer than two experts"}
    _, stats = _mixing(ctx, "switch")
    save_json({"method": "A_S", "experts": list(ctx.experts), **stats, "machine": machine()},
              ctx.paths.card(Stage.switch))
    return {**stats["best"], "wall_time_s": stats["wall_time_s"]}


@stage(Stage.distill, reads=("eval", "expert", "distill", "attack"), writes=("distill/*",))
def stage_distill(ctx: Context) -> dict:
    """Distil A_W into kappa_D (MSE) and kappa* (``distill.robust``) from a saved replay buffer; kappa*'s robust
    strength is chosen on validation, clean and under the evaluation's attacks (:func:`robust_without_loss`)."""
    cfg, d = ctx.cfg, ctx.cfg.distill
    path = teacher_path(ctx.run_dir)
    if not path.is_file():
        raise ArtefactError(f"the teacher (A_W or A_W∇) was not found at {path}: run stage=mix into this run dir first")
    teacher = load_policy(path, ctx.experts, ctx.plant())
    out, buffer_path = ctx.paths.of(Stage.distill), ctx.paths.teacher_pairs()
    if buffer_path.exists():
        buffer = load_buffer(buffer_path, d.batch_size)
        log.info("distill: reusing %d teacher pairs from %s", len(buffer), buffer_path)
    else:
        buffer = collect_teacher_data(teacher, d, ctx.plant(d.num_rollouts, seed=d.seed))
        save_buffer(buffer, buffer_path)
    results, students = {}, {}
    for method, loss in (("kappa_D", "mse"), ("kappa_star", d.robust)):
        if ctx.resume and ctx.paths.student_card(method).is_file():  # finished before the run was interrupted
            students[method] = MLPController.load(out / f"{method}.pt")  # refuses a corrupt checkpoint, naming it
            results[method] = load_json(ctx.paths.student_card(method))["validation"]
            log.info("%s: reused from %s", method, out)
            continue
        plants = (ctx.plant(), ctx.plant(d.num_rollouts, seed=d.seed))  # the loss's, and DAgger's rollouts
        if method == "kappa_D":
            student, stats, aggregated = distil(buffer, teacher, d, loss, method, *plants, ctx.validation, ctx.logger)
        else:  # never less safe than its teacher: the robust strength is chosen on validation
            student, stats, aggregated = robust_without_loss(
                buffer, teacher, d, loss, students["kappa_D"], *plants, ctx.validation, ctx.logger,
                robustness=lambda c: validation_worst(ctx, c))
        if aggregated is not None:
            save_buffer(aggregated, out / f"buffer_{method}.pt")
        metrics = ctx.validation(student)
        card = {"method": method, "system": cfg.system.name, "seed": int(cfg.seed),
                "architecture": asdict(student.spec), "distill": OmegaConf.to_container(d, resolve=True),
                "training": stats, "validation": metrics, "machine": machine()}
        student.save(out / f"{method}.pt", card=card)
        save_json(card, ctx.paths.student_card(method))
        log.info("%s: %s (%.0f s)", method, brief(metrics), stats["wall_time_s"])
        results[method], students[method] = {**metrics, "wall_time_s": stats["wall_time_s"]}, student
    return results


@stage(Stage.evaluate, reads=("eval", "expert", "attack", "parallel", "num_threads"),
       writes=("evaluate/*", "results.json", "evaluation_states.pt"))
def stage_evaluate(ctx: Context) -> dict:
    """Every method, clean and under every attack, into ``results.json``. With ``parallel=true`` the side lane has
    been evaluating every method but kappa* while ``refine`` ran (in a resumed run, one is started now); this process
    evaluates kappa*, then both take the methods no one has taken yet (:class:`EvaluationShare`). Each method's
    evaluation is seeded on its own: the split changes no number."""
    ctx.wait_for(*SIDE_LANE)
    cfg, start = ctx.cfg, time.perf_counter()
    save_torch(evaluation_set_record(ctx.evaluation.states, cfg.eval), ctx.paths.evaluation_states)
    plant = ctx.plant()
    methods = load_methods(ctx.experts, plant, ctx.run_dir)
    share, lane = EvaluationShare(ctx.run_dir), ctx.lane if ctx.lane_evaluates else None
    started = None
    if lane is None:
        share.clear()
        if cfg.parallel and lanes_available() and len(methods) > 1:
            lane = started = SideLane(evaluate_some, (cfg, ctx.run_dir, list(methods)), "evaluate (the methods it "
                                      "claims first)", ctx.paths.log)
    later = EARLY_EVALUATION["changed_later"]  # first: the side lane leaves them to this process
    order = [n for n in methods if n in later] + [n for n in methods if n not in later]
    try:
        evaluate_claimed({n: methods[n] for n in order}, share, ctx.evaluation, configured(cfg), int(cfg.seed),
                         "main process", ctx.logger)
        for name in methods:
            if lane is not None:
                lane.wait_for(share.entry(name), f"evaluate {name}")
    finally:
        if started is not None:
            started.close()
    out = evaluate_methods({}, ctx.evaluation, configured(cfg), seed=int(cfg.seed))  # the settings' labels
    out["methods"] = {name: load_json(share.entry(name)) for name in methods}
    out["wall_time_s"] = time.perf_counter() - start
    results = {"system": cfg.system.name, "seed": int(cfg.seed),
               "eval": {"num_initial_states": int(cfg.eval.num_initial_states), "seed": int(cfg.eval.seed)},
               "energy_unit": cfg.system.energy_unit, "selected": selections(ctx.run_dir),
               "robust_distillation": robust_tradeoff(ctx.run_dir), **out,
               # the S_r no controller beats on these states; a state some method saves needs no LP
               "saveable": saveable_bound(plant, ctx.evaluation.states, saved_by(plant, *methods.values()))}
    save_json(results, ctx.paths.results)
    log.info("evaluate: %d methods x %d settings in %.0f s (%d of them in the side lane)", len(out["methods"]),
             1 + len(out["attacks"]), out["wall_time_s"], sum(share.by(n) == SIDE for n in methods))
    return {"wall_time_s": out["wall_time_s"]}


def evaluate_some(cfg: DictConfig, run_dir: Path, names: list[str] | None = None, ctx: Context | None = None) -> None:
    """The side lane's share of ``evaluate``: of the methods ``names`` (None: every method but kappa*), those it
    claims before the main process does (:class:`EvaluationShare`)."""
    if ctx is None:
        register()  # the config's resolvers (``${cocktail.zoo:}``), which a new process has not registered yet
        torch.set_num_threads(cfg.num_threads)
        ctx = Context(cfg, run_dir)
        ctx.log_for(Stage.evaluate, afresh=False)
    methods = load_methods(ctx.experts, ctx.plant(), run_dir, report_missing=False)  # the main process reports them
    names = [n for n in methods if n not in EARLY_EVALUATION["changed_later"]] if names is None else names
    evaluate_claimed({n: methods[n] for n in names}, EvaluationShare(run_dir), ctx.evaluation, configured(cfg),
                     int(cfg.seed), SIDE, ctx.logger)


@stage(Stage.export, reads=("expert",), writes=("controllers/*",))
def stage_export(ctx: Context) -> dict:
    """Every method's controller to ``controllers/<method>.onnx`` and ``.pt`` (clipped to U), for external tools."""
    plant = ctx.plant()
    written = {}
    for name, controller in load_methods(ctx.experts, plant, ctx.run_dir).items():
        path = export_controller(name.replace(":", "_"), controller, ctx.cfg, plant, ctx.run_dir)
        written[name] = None if path is None else str(path)
    return {"exported": written}


@stage(Stage.verify, reads=("eval", "expert", "verifier", "parallel", "num_threads"),
       writes=("verification.json", "verify/*", "figures/certified_*", "figures/reach_*", "figures/invariant_*",
               "figures/counterexample_*"))
def stage_verify(ctx: Context) -> dict:
    """The selected verifiers (``verifier=...``) on the students, into ``verification.json``."""
    if not ctx.cfg.verifier.kinds:
        log.info("verify: no verifier selected (verifier=none)")
        return {}
    out = verify_controllers(ctx.cfg, ctx.run_dir)
    return {name: {k: v.get("time_s") for k, v in r.items()} for name, r in out["controllers"].items()}


@stage(Stage.report, reads=("eval", "expert", "attack", "report"), writes=("results.md", "figures/*"))
def stage_report(ctx: Context) -> dict:
    """results.md and the figures, from results.json and the run's controllers."""
    from cocktail.report.figures import run_figures
    from cocktail.report.tables import write_report

    methods = load_methods(ctx.experts, ctx.plant(), ctx.run_dir)
    figures = run_figures(ctx.cfg, methods, ctx.evaluation.states)
    path = write_report(load_json(ctx.paths.results), figures, ctx.run_dir, ctx.logger)
    log.info("report: %s", path)
    return {"report": str(path)}
