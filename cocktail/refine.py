"""The stages that train through the closed loop: ``refine`` (kappa* fine-tuned by gradient, or by CMA-ES where the
plant gives no gradient) and ``direct`` (the baseline trained from scratch, with no expert)."""

from __future__ import annotations

import logging
from pathlib import Path

import torch
from omegaconf import DictConfig, OmegaConf

from cocktail.attacks import attack_without_plant_gradient, make_attack
from cocktail.checkpoint import load_buffer, seeded
from cocktail.closed_loop import NotDifferentiable, check_differentiable, train_closed_loop
from cocktail.config import Stage
from cocktail.context import Context, stage
from cocktail.evaluate import not_less_robust, safe_rates, validation_worst
from cocktail.evolve import train_without_gradients
from cocktail.io import load_json, load_torch, save_json
from cocktail.lanes import MAIN, SIDE, WorkShare
from cocktail.layout import RunDir
from cocktail.machine import machine
from cocktail.methods import METHODS, artefact, teacher_path
from cocktail.metrics import brief, equally_safe
from cocktail.nets import CHECKPOINT_KIND, MLPController, MLPSpec
from cocktail.ppo import load_policy
from cocktail.provable import candidate_settings, certified_share, linear_start, lqr_network_start, most_provable
from cocktail.systems import ControlSystem
from cocktail.verify.lipschitz import controller_spectral_product

log = logging.getLogger("cocktail")


def _differentiable_plant(ctx: Context, stage: str, quiet: bool = False) -> tuple[ControlSystem | None, str]:
    """The plant, or None and why no gradient flows through it (the stage's skip reason; ``quiet``: not logged)."""
    plant = ctx.plant()
    try:
        check_differentiable(plant)
    except NotDifferentiable as e:
        if not quiet:
            log.warning("%s: %s, %s", stage, "without gradients" if stage == "refine" and
                        ctx.cfg.refine.gradient_free.enabled else "skipped", e)
        return None, str(e)
    return plant, ""


@stage(Stage.refine, reads=("eval", "expert", "refine", "attack", "distill.batch_size", "distill.hidden",  # verifier's:
                            "verifier.certified", "verifier.reach", "verifier.invariant", "verifier.memory_gb"),
       writes=("refine/*", "saveable/*"))  # it chooses between candidates by their certified shares
def stage_refine(ctx: Context) -> dict:
    """Fine-tune kappa* through the differentiable closed loop; it replaces the distilled kappa* only if it is
    chosen on validation (:func:`cocktail.metrics.choose`). With ``refine.linear.enabled`` a linear kappa* (from the
    plant's LQR), with ``refine.lqr_network.enabled`` a ReLU network started at the LQR, is refined beside it, and the
    candidates are chosen between with the certified share of the validation states among the criteria
    (:mod:`cocktail.provable`). The side lane, where there is one, trains the candidates it claims first
    (:func:`refine_some`): each candidate's training is seeded on its own, so the split changes no number."""
    cfg, r, out = ctx.cfg, ctx.cfg.refine, ctx.paths.of(Stage.refine)
    if not r.enabled:
        return {"skipped": "refine.enabled=false"}
    if ctx.resume and (out / "card.json").is_file():
        return load_json(out / "card.json")["summary"]
    plant, why = _differentiable_plant(ctx, "refine")
    if plant is None:
        return _refine_without_gradients(ctx, why) if r.gradient_free.enabled else {"skipped": why}
    runs = _candidates(ctx, plant)
    share, lane = CandidateShare(ctx.run_dir), ctx.lane if ctx.lane_refines else None
    if lane is None:
        share.clear()
    refiner = _Refiner(ctx, plant)
    refined, cards = {}, {}
    for name, (start, train) in runs.items():
        if share.claim(name, MAIN):
            refined[name], cards[name] = refiner.train(name, start, train)
    for name in runs:
        if name not in refined:  # the side lane's
            lane.wait_for(share.result(name, ".pt"), f"refine {name}")
            refined[name], cards[name] = share.load(name)
    refined, cards = {n: refined[n] for n in runs}, {n: cards[n] for n in runs}  # the candidates' order breaks ties
    candidates = {name: dict(card["best"]) for name, card in cards.items()}
    if len(equally_safe(candidates)) > 1:  # the proof decides only between equally safe ones
        for name in candidates:
            candidates[name]["certified"] = certified_share(refined[name], plant, cfg.verifier,
                                                            ctx.validation.states, int(cfg.seed))
    chosen = most_provable(candidates, r.certified_tolerance)
    card = {**cards[chosen], "candidates": {n: {"validation": candidates[n], "selected": c["selected"],
                                                "wall_time_s": c["wall_time_s"], "seconds": c["seconds"],
                                                "history": c["history"], "trained_by": share.by(n)}
                                            for n, c in cards.items()}}
    distilled_path = ctx.run_dir / METHODS["kappa_star"].extra["path"]
    target = ctx.run_dir / METHODS["kappa_star"].extra["refined"]
    accepted = chosen != "network" or card["selected"] != "start"
    card["selected"] = ("distilled" if not accepted else f"refined ({card['selected']})") + (
        f", {chosen}" if len(runs) > 1 else "")
    card["wall_time_s"] = sum(c["wall_time_s"] for c in cards.values())
    if accepted:
        refined[chosen].save(target, card={"method": "kappa_star", "refined_from": str(distilled_path), **card})
    else:
        target.unlink(missing_ok=True)  # a stale refinement from an earlier run must not stand in for kappa*
        log.info("refine: no iterate beat the distilled kappa* on validation; it is kept")
    summary = {**candidates[chosen], "selected": card["selected"], "wall_time_s": card["wall_time_s"]}
    save_json({**card, "summary": summary, "refine": OmegaConf.to_container(r, resolve=True), "machine": machine()},
              out / "card.json")
    log.info("refine: kappa* is %s (%s, %.0f s)", card["selected"], brief(candidates[chosen]), card["wall_time_s"])
    return summary


def _candidates(ctx: Context, plant: ControlSystem) -> dict[str, tuple[MLPController, DictConfig]]:
    """refine's candidates, in the order that breaks their ties: name -> (start, training settings)."""
    r = ctx.cfg.refine
    runs = {"network": (MLPController.load(ctx.run_dir / METHODS["kappa_star"].extra["path"]), r)}
    if r.linear.enabled:
        runs["linear"] = (linear_start(plant), candidate_settings(r, "linear"))
    if r.lqr_network.enabled:
        runs["lqr_network"] = (lqr_network_start(ctx.cfg, plant), candidate_settings(r, "lqr_network"))
    return runs


class _Refiner:
    """What every candidate's training reads (the teacher and its states, kappa_D's Lipschitz budget), read once."""

    def __init__(self, ctx: Context, plant: ControlSystem):
        r, self.ctx, self.plant = ctx.cfg.refine, ctx, plant
        self.teacher = load_policy(teacher_path(ctx.run_dir), ctx.experts, plant)
        self.states = load_buffer(ctx.paths.teacher_pairs(), ctx.cfg.distill.batch_size)[:]["state"]
        self.plain = MLPController.load(artefact(ctx.run_dir, "kappa_D"))
        self.budget = r.lipschitz_budget * controller_spectral_product(self.plain) if r.lipschitz_budget else None

    def train(self, name: str, start: MLPController, train: DictConfig) -> tuple[MLPController, dict]:
        ctx, plant, out = self.ctx, self.plant, self.ctx.paths.of(Stage.refine)
        tag, checkpoint = ("refine", "checkpoint.pt") if name == "network" else (f"refine_{name}", f"{name}.pt")
        refined, card = train_closed_loop(
            start, plant, train, ctx.validation, tag, teacher=self.teacher, teacher_states=self.states,
            attack_box=plant.attack_box(train.attack_frac), lipschitz_budget=self.budget, logger=ctx.logger,
            checkpoint=out / checkpoint, resume=ctx.resume, witnesses=(self.teacher, *ctx.experts.values()),
            proof_cache=ctx.paths.saveable)
        card["lipschitz"] = {"kappa_D": controller_spectral_product(self.plain),
                             "start": controller_spectral_product(start), "budget": self.budget,
                             "end": controller_spectral_product(refined)}
        return refined, card


class CandidateShare(WorkShare):
    """How the two processes share refine's candidates (:class:`~cocktail.lanes.WorkShare`): each trained candidate,
    with its card, goes to ``refine/candidates/<name>.pt``."""

    def __init__(self, run_dir: Path):
        super().__init__(RunDir(run_dir).of(Stage.refine), "candidates")

    def save(self, name: str, controller: MLPController, card: dict) -> None:
        controller.save(self.result(name, ".pt"), card=card)

    def load(self, name: str) -> tuple[MLPController, dict]:
        path = self.result(name, ".pt")
        return MLPController.load(path), load_torch(path, kind=CHECKPOINT_KIND)["card"]


def refine_some(ctx: Context) -> None:
    """The side lane's share of ``refine`` (beside the main process's, once distill is done): the candidates it
    claims first, from the last (:class:`CandidateShare`); nothing where there is one candidate, which the main
    process, there first, takes."""
    r = ctx.cfg.refine
    if not (r.enabled and (r.linear.enabled or r.lqr_network.enabled)):
        return
    ctx.wait_for_main(Stage.distill)
    plant, _ = _differentiable_plant(ctx, "refine", quiet=True)
    if plant is None:
        return
    runs, share, refiner = _candidates(ctx, plant), CandidateShare(ctx.run_dir), None
    ctx.log_for(Stage.refine, afresh=False)
    for name in reversed(runs):
        if share.claim(name, SIDE):
            refiner = refiner or _Refiner(ctx, plant)
            share.save(name, *refiner.train(name, *runs[name]))
            log.info("refine: candidate %s trained in the side lane", name)


@stage(Stage.direct, reads=("eval", "expert", "direct"), writes=("direct/*", "saveable/*"))  # experts: witnesses only
def stage_direct(ctx: Context) -> dict:
    """The frontier baseline: a controller of ``direct``'s own architecture trained from scratch through the closed
    loop, with no expert."""
    d, out = ctx.cfg.direct, ctx.paths.of(Stage.direct)
    if not d.enabled:
        return {"skipped": "direct.enabled=false"}
    plant, why = _differentiable_plant(ctx, "direct")
    if plant is None:
        return {"skipped": why}
    with seeded(d.seed):
        u_max = torch.maximum(plant.u_low.abs(), plant.u_high.abs()).tolist()
        student = MLPController(MLPSpec(plant.obs_dim, plant.control_dim, list(d.hidden), d.activation, d.output,
                                        u_max if d.output == "tanh" else None))
    trained, card = train_closed_loop(  # the experts spare saveable_only's LPs; direct's training never sees them
        student, plant, d, ctx.validation, "direct", attack_box=plant.attack_box(d.attack_frac), logger=ctx.logger,
        checkpoint=out / "checkpoint.pt", resume=ctx.resume, witnesses=tuple(ctx.experts.values()),
        proof_cache=ctx.paths.saveable)  # refine draws the same pool: its proofs are read, not made again
    trained.save(artefact(ctx.run_dir, "direct"), card={"method": "direct", **card})
    save_json({**card, "direct": OmegaConf.to_container(d, resolve=True), "machine": machine()}, out / "card.json")
    log.info("direct: %s (%.0f s)", brief(card["best"]), card["wall_time_s"])
    return {**card["best"], "wall_time_s": card["wall_time_s"]}


def _kappa_d_worst(ctx: Context) -> dict | None:
    """kappa_D's worst cases under attack on validation as the distillation computed them (its card), if it did: the
    same states and attacks, since the scheduler refuses a refine whose settings the distillation read otherwise."""
    card = ctx.paths.student_card("kappa_star")
    return load_json(card)["training"].get("kappa_D_worst") if card.is_file() else None


def _refine_without_gradients(ctx: Context, why: str) -> dict:
    """refine on a plant no gradient flows through: CMA-ES from the distilled kappa* (:mod:`cocktail.evolve`), kept
    only if chosen over it on validation and, as the distillation asks of kappa*, not less safe than kappa_D under
    attack there (:func:`cocktail.evaluate.not_less_robust`)."""
    es, out = ctx.cfg.refine.gradient_free, ctx.paths.of(Stage.refine)
    distilled_path = ctx.run_dir / METHODS["kappa_star"].extra["path"]
    floor = _kappa_d_worst(ctx)
    if floor is None:  # a run dir distilled before the card kept them
        floor = validation_worst(ctx, MLPController.load(ctx.run_dir / METHODS["kappa_D"].extra["path"]))
    plant = ctx.plant()
    attack = attack_without_plant_gradient(ctx.cfg, es.attack, "refine.gradient_free.attack")
    attack = None if attack is None else make_attack(attack, es.attack_eps, plant, seed=int(es.seed))
    refined, card = train_without_gradients(MLPController.load(distilled_path), plant, es, ctx.validation,
                                            logger=ctx.logger, progress=False,
                                            robust=lambda c: not_less_robust(validation_worst(ctx, c), floor),
                                            attack=attack)
    card["kappa_D_worst"] = safe_rates(floor)
    target = ctx.run_dir / METHODS["kappa_star"].extra["refined"]
    accepted = card["selected"] != "start"
    card["selected"] = f"refined without gradients ({card['selected']})" if accepted else "distilled"
    card["why_gradient_free"] = why
    if accepted:
        refined.save(target, card={"method": "kappa_star", "refined_from": str(distilled_path), **card})
    else:
        target.unlink(missing_ok=True)  # a stale refinement from an earlier run must not stand in for kappa*
    summary = {**card["best"], "selected": card["selected"], "wall_time_s": card["wall_time_s"]}
    save_json({**card, "summary": summary, "refine": OmegaConf.to_container(ctx.cfg.refine, resolve=True),
               "machine": machine()}, out / "card.json")
    log.info("refine: kappa* is %s (%s, %.0f s)", card["selected"], brief(card["best"]), card["wall_time_s"])
    return summary
