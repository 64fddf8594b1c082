"""Sweeps through Hydra's launchers, reproducibility, and detection of corrupt artefacts."""

import dataclasses
import json
import subprocess
import sys

import pytest
from conftest import ROOT, make_cfg

from cocktail.io import ArtefactError, load_json, save_json
from cocktail.schedule import run


def cocktail(*args):
    return subprocess.run([sys.executable, "-m", "cocktail.main", *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=600)


@pytest.mark.slow  # an end-to-end run: `pytest -m 'not slow'` leaves it out
@pytest.mark.parametrize("launcher", ["joblib", "submitit_local"])
def test_multirun_through_launcher(launcher, tmp_path):
    extra = ["hydra.launcher.n_jobs=2"] if launcher == "joblib" else []
    proc = cocktail("-m", "system=oscillator,threed", "stage=plant", "eval.num_initial_states=20",
                    f"hydra/launcher={launcher}", f"hydra.sweep.dir={tmp_path}", *extra)
    assert proc.returncode == 0, proc.stderr[-2000:]
    summaries = [load_json(tmp_path / str(i) / "stages" / "plant.json") for i in (0, 1)]
    assert all(0 <= s["safe_rate"] <= 1 for s in summaries)


def test_slurm_launcher_config_composes():
    proc = cocktail("--cfg", "hydra", "hydra/launcher=cocktail_slurm")
    assert proc.returncode == 0, proc.stderr
    assert "SlurmLauncher" in proc.stdout and "cpus_per_task: 2" in proc.stdout


def tiny_cfg(*extra):
    return make_cfg("system=oscillator", "budget=smoke", "eval.num_initial_states=40", "attack=[fgsm]",
                    "attack.fgsm.eps=[0.1]", "distill.steps=100", "mix.total_frames=3200", "switch.total_frames=3200",
                    "verifier=none",  # results.json does not depend on verification
                    "parallel=false",  # a side lane costs a second process's start (torch's import): asked for below
                    *extra)


def tiny(run_dir, *extra):
    run(tiny_cfg(*extra), run_dir)
    return json.loads((run_dir / "results.json").read_text())


@pytest.mark.slow  # an end-to-end run: `pytest -m 'not slow'` leaves it out
def test_same_config_and_seed_give_the_same_results(tmp_path):
    """Also with A_S, direct and a refine candidate (of two) in a second process (parallel=true, the default)
    against one process."""
    two = "refine.linear.enabled=true"
    a, b = tiny(tmp_path / "a", "parallel=true", two), tiny(tmp_path / "b", two)
    lane_log = (tmp_path / "a" / "main.log").read_text()  # the side lane's own lines
    assert "(side lane) switch:" in lane_log and "(side lane) direct:" in lane_log
    claims = {f.name: f.read_text() for f in (tmp_path / "a" / "evaluate" / "claims").iterdir()}
    assert claims["kappa_star"] == "main process" and "side lane" in claims.values()  # methods evaluated there
    assert set((tmp_path / "b" / "evaluate" / "claims").iterdir()) and "side lane" not in {
        f.read_text() for f in (tmp_path / "b" / "evaluate" / "claims").iterdir()}
    for r in (a, b):
        r.pop("wall_time_s")
        r.pop("machine")
    assert a == b
    c = tiny(tmp_path / "c", "seed=1", two)
    assert c["methods"]["A_W"] != a["methods"]["A_W"] or c["methods"]["kappa_star"] != a["methods"]["kappa_star"]


@pytest.mark.slow  # an end-to-end run: `pytest -m 'not slow'` leaves it out
def test_refine_candidates_trained_in_the_side_lane_give_the_same_kappa_star(tmp_path):
    """The side lane's share of refine (refine_some) stands in for the main process's training, number for number."""
    from cocktail.config import Stage
    from cocktail.context import STAGES, WALL, Context, marker, summary
    from cocktail.refine import CandidateShare, refine_some

    extra = ("refine.linear.enabled=true",)  # two candidates: the network and the linear one
    tiny(tmp_path, *extra)
    card = tmp_path / "refine" / "card.json"
    alone = json.loads(card.read_text())
    assert {c["trained_by"] for c in alone["candidates"].values()} == {"main process"}
    ctx = Context(tiny_cfg(*extra), tmp_path, resume=False)
    CandidateShare(tmp_path).clear()
    refine_some(ctx)  # as the side lane would: it claims every candidate no one has, from the last

    class Lane:  # the side lane has finished: what the main process waits for is there
        def wait_for(self, path, what):
            assert path.is_file(), what

    ctx.lane, ctx.lane_refines = Lane(), True
    STAGES[Stage.refine].run(ctx)
    done = load_json(marker(tmp_path, Stage.refine))  # the pipeline's marker: its stage's own clock, not its summary
    assert done[WALL] > 0 and WALL not in summary(tmp_path, Stage.refine)
    shared = json.loads(card.read_text())
    assert {c["trained_by"] for c in shared["candidates"].values()} == {"side lane"}
    for key in ("selected", "best", "history"):
        assert shared[key] == alone[key]
    for name, c in alone["candidates"].items():
        assert shared["candidates"][name]["validation"] == c["validation"]


@pytest.mark.slow  # an end-to-end run: `pytest -m 'not slow'` leaves it out
def test_corrupt_artefacts_are_reported_by_name(tmp_path):
    from cocktail.methods import teacher_path

    tiny(tmp_path)
    teacher = teacher_path(tmp_path)  # A_W or A_W∇, whichever the mix stage chose
    teacher.write_bytes(teacher.read_bytes()[:64])
    with pytest.raises(ArtefactError, match=teacher.name.replace(".", r"\.")):
        tiny(tmp_path, "stage=distill")
    (tmp_path / "results.json").write_text('{"system": "oscill')
    with pytest.raises(ArtefactError, match="results.json"):
        load_json(tmp_path / "results.json")
    marker = tmp_path / "stages" / "plant.json"
    marker.write_text("{broken")
    with pytest.raises(ArtefactError, match="plant.json"):
        tiny(tmp_path)


def test_a_stage_run_on_its_own_may_change_only_settings_no_earlier_stage_read(tmp_path):
    """stage=X into a run dir: a setting an earlier finished stage read is refused, naming that stage (the run dir
    would hold seed 0's policy and seed 5's verification); what each stage read is its marker's record, not a table.
    X's own settings are recorded as the run's, and the later stages' markers dropped."""
    from cocktail.config import ConfigError, Stage
    from cocktail.context import READS, marker, reads
    from cocktail.schedule import fingerprint

    base = ("system=oscillator", "stage=plant", "eval.num_validation_states=20")
    run(make_cfg(*base), tmp_path)
    recorded = reads(tmp_path, Stage.plant)  # what the plant stage's code read, as it ran
    assert recorded["eval.num_validation_states"] == 20 and recorded["seed"] == 0
    assert not any(k.startswith(("verifier", "mix", "attack")) for k in recorded)
    # the validation summaries carry the selection's level, so the first stage that scores on them read it
    with pytest.raises(ConfigError, match=r"stage=evaluate would mix.*stage plant read eval.same_safety_level "
                                          r"\(0.05 -> 0.2\)"):
        run(make_cfg(*base[:1], "stage=evaluate", base[2], "eval.same_safety_level=0.2"), tmp_path)
    # as if later stages had run: mix read its own settings, cartpole's refine the certified verifier's cells; a
    # marker written before reads were recorded counts as having read every setting
    fake = {Stage.mix: {"mix.bound": 2.0}, Stage.refine: {"verifier.certified.cells": 16},
            Stage.verify: {"verifier.kinds": []}, Stage.report: {}}
    for stage, read in fake.items():
        save_json({READS: read}, marker(tmp_path, stage))
    with pytest.raises(ConfigError, match=r"stage=evaluate would mix.*stage mix read mix.bound \(2.0 -> 3.0\)"):
        run(make_cfg(*base[:1], "stage=evaluate", base[2], "mix.bound=3"), tmp_path)
    with pytest.raises(ConfigError, match=r"stage=verify would mix.*stage refine read verifier.certified.cells "
                                          r"\(16 -> 4\).*run stage=refine first"):
        run(make_cfg(*base[:1], "stage=verify", base[2], "verifier.certified.cells=4"), tmp_path)
    with pytest.raises(ConfigError, match=r"stage=verify would mix.*stage plant read seed \(0 -> 5\)"):
        run(make_cfg(*base[:1], "stage=verify", base[2], "seed=5"), tmp_path)
    assert marker(tmp_path, Stage.report).is_file()  # nothing changed by a refused run
    verify = make_cfg(*base[:1], "stage=verify", base[2], "verifier=lipschitz", "verifier.controllers=[]")
    with pytest.raises(ArtefactError, match="nothing to verify"):  # allowed: no earlier stage read verifier.kinds
        run(verify, tmp_path)
    assert load_json(tmp_path / "stages" / "config.json") == fingerprint(verify)
    assert marker(tmp_path, Stage.mix).is_file() and not marker(tmp_path, Stage.report).is_file()
    with pytest.raises(ConfigError, match=r"verifier\.kinds.*run stage=verify"):  # the old command now names it
        run(make_cfg(*base[:1], base[2]), tmp_path)
    save_json({}, marker(tmp_path, Stage.mix))  # an old marker: it read everything
    with pytest.raises(ConfigError, match=r"stage mix read .*direct\.batch_size \(1024 -> 7\)"):
        run(make_cfg(*base[:1], "stage=verify", base[2], "verifier=lipschitz", "direct.batch_size=7"), tmp_path)


def test_a_plant_with_an_unbounded_x_resumes(tmp_path):
    """config.json stores X's infinite bounds as null: the same settings must still compare equal (cartpole)."""
    from cocktail.schedule import check_resumable, fingerprint

    cfg = make_cfg("system=cartpole", "stage=verify")
    save_json(fingerprint(cfg), tmp_path / "stages" / "config.json")
    check_resumable(cfg, tmp_path)
    check_resumable(make_cfg("system=cartpole"), tmp_path)


def test_a_run_made_before_a_setting_was_added_resumes_if_the_setting_keeps_its_default(tmp_path):
    """A newer Cocktail adds settings (system.gym, report.region_cells): a run dir whose config.json lacks them was
    made with their defaults, so it resumes; given another value, it is refused naming the setting."""
    from cocktail.config import ConfigError
    from cocktail.schedule import check_resumable, fingerprint

    cfg = make_cfg("system=oscillator")
    older = {k: v for k, v in fingerprint(cfg).items()
             if k not in ("system.gym", "system.observation", "report.region_cells")}
    save_json(older, tmp_path / "stages" / "config.json")
    check_resumable(cfg, tmp_path)
    with pytest.raises(ConfigError, match=r"report.region_cells \(None -> 7\)"):
        check_resumable(make_cfg("system=oscillator", "report.region_cells=7"), tmp_path)
    del older["attack.pgd.steps"]  # 5 in conf/attack/pgd.yaml, not the schema's 1: not a setting that was added
    save_json(older, tmp_path / "stages" / "config.json")
    with pytest.raises(ConfigError, match=r"attack.pgd.steps \(None -> 5\)"):
        check_resumable(cfg, tmp_path)


def test_resume_under_other_settings_is_refused_naming_them(tmp_path):
    from cocktail.config import ConfigError
    from cocktail.schedule import check_resumable

    run(make_cfg("system=oscillator", "stage=plant", "eval.num_validation_states=20"), tmp_path)
    assert (tmp_path / "stages" / "plant.json").is_file()
    check_resumable(make_cfg("system=oscillator", "eval.num_validation_states=20"), tmp_path)  # same: resumes
    with pytest.raises(ConfigError, match=r"system\.name \('oscillator' -> 'threed'\)"):
        check_resumable(make_cfg("system=threed", "eval.num_validation_states=20"), tmp_path)
    with pytest.raises(ConfigError, match=r"seed \(0 -> 1\)"):
        run(make_cfg("system=oscillator", "eval.num_validation_states=20", "seed=1"), tmp_path)
    for stale in ("results.json", "results.md", "verification.json"):
        (tmp_path / stale).write_text("{}")
    check_resumable(make_cfg("system=threed", "fresh=true"), tmp_path)  # explicit: start afresh
    assert not (tmp_path / "stages").exists()
    assert not any((tmp_path / stale).exists() for stale in ("results.json", "results.md", "verification.json"))


def test_tensorboard_holds_one_point_per_step_after_a_resume_and_a_rerun(tmp_path, monkeypatch):
    """As TensorBoard's UI loads the run dir: a resumed stage that redoes its work (distill has no checkpoint) adds no
    second point at a step, and a stage run again on its own replaces its curve and the later stages' curves."""
    from tensorboard.backend.event_processing.event_multiplexer import EventMultiplexer

    from cocktail import schedule
    from cocktail.config import Stage
    from cocktail.context import Context, marker

    def curves():
        mux = EventMultiplexer().AddRunsFromDirectory(str(tmp_path / "tensorboard")).Reload()
        return {(run, tag): [(e.step, e.value) for e in mux.Scalars(run, tag)]
                for run, tags in mux.Runs().items() for tag in tags["scalars"]}

    value = {"v": 3.0}

    def fake_stage(ctx):
        for step in (0, 200):
            ctx.logger.log_scalar("distill/kappa_D/mse", value["v"] - step / 100, step=step)
        return {}

    for stage in (Stage.distill, Stage.evaluate):
        monkeypatch.setitem(schedule.STAGES, stage, dataclasses.replace(schedule.STAGES[stage], run=fake_stage))
    cfg = make_cfg("system=oscillator")
    for _ in range(2):  # the second: a run killed before distill's marker was written, resumed
        ctx = Context(cfg, tmp_path, resume=True)
        schedule.run_stages(ctx, [Stage.distill, Stage.evaluate], reuse=True)
        ctx.logger.close()
        marker(tmp_path, Stage.distill).unlink()
        marker(tmp_path, Stage.evaluate).unlink()
    assert curves()[("distill", "distill/kappa_D/mse")] == [(0, 3.0), (200, 1.0)]
    value["v"] = 5.0
    schedule.drop_later_markers(tmp_path, Stage.distill)  # as stage=distill does
    ctx = Context(cfg, tmp_path)
    schedule.run_stages(ctx, [Stage.distill], reuse=False)
    ctx.logger.close()  # as the pipeline does at its end: an open writer may not have written its events yet
    assert curves() == {("distill", "distill/kappa_D/mse"): [(0, 5.0), (200, 3.0)]}  # evaluate's stale curve gone


def test_a_stage_that_reads_a_setting_it_does_not_declare_is_refused_after_keeping_its_work(tmp_path, monkeypatch):
    from cocktail import schedule
    from cocktail.config import Stage
    from cocktail.context import Context, marker, summary

    assert set(schedule.STAGES) == set(Stage) - {Stage.all}  # importing the scheduler declares every stage

    def reads_the_mixing(ctx):  # distill declares distill, not mix
        return {"lr": float(ctx.cfg.distill.lr) + float(ctx.cfg.mix.lr)}

    monkeypatch.setitem(schedule.STAGES, Stage.distill,
                        dataclasses.replace(schedule.STAGES[Stage.distill], run=reads_the_mixing))
    ctx = Context(make_cfg("system=oscillator"), tmp_path)
    declared = r"stage distill read settings it does not declare: mix, mix\.lr;"
    with pytest.raises(schedule.UndeclaredRead, match=declared):
        schedule.run_stages(ctx, [Stage.distill], reuse=False)
    assert "lr" in summary(tmp_path, Stage.distill) and marker(tmp_path, Stage.distill).is_file()


def test_a_side_lane_that_cannot_start_falls_back_or_leaves_its_error_in_the_log(tmp_path, monkeypatch, caplog):
    """Inside a launcher's worker (a start method of its own) the run says it uses one process; a lane that dies
    before its logging starts still leaves its traceback in the log the error message names."""
    import multiprocessing

    from conftest import FailsToUnpickle

    from cocktail import lanes

    lane = lanes.SideLane(print, (FailsToUnpickle(),), "a doomed lane", tmp_path / "main.log")
    with pytest.raises(ArtefactError, match=r"stopped \(exit code 1\).*main\.log"):
        lane.wait_for(tmp_path / "never", "switch")
    lane.close()
    assert "cannot find context for 'loky'" in (tmp_path / "main.log").read_text()
    monkeypatch.setattr(multiprocessing, "get_start_method", lambda allow_none=False: "loky")
    monkeypatch.setattr(lanes, "_told", False)
    with caplog.at_level("INFO", logger="cocktail"):
        assert not lanes.available() and not lanes.available()
    assert [r.getMessage() for r in caplog.records] == [
        "parallel=true, but one process: this process runs under the 'loky' start method (a launcher's worker), "
        "which a child cannot take"]


def test_a_stopped_side_lane_exits_through_its_own_clean_up(tmp_path):
    """The main process stopping its lane (Ctrl-C, a failure) asks it to stop as Ctrl-C would: it exits by its own
    clean-up (exit code 130), not killed (-15), so no semaphore is left for the resource tracker to warn about."""
    import time

    from conftest import holds_a_semaphore_and_waits

    from cocktail.lanes import SideLane

    lane = SideLane(holds_a_semaphore_and_waits, (tmp_path / "started",), "a long lane", tmp_path / "main.log")
    while not (tmp_path / "started").is_file():  # inside its target
        assert lane.process.is_alive()
        time.sleep(0.1)
    start = time.perf_counter()
    lane.close()
    assert lane.process.exitcode == 130 and time.perf_counter() - start < 10
    assert "a long lane interrupted" in (tmp_path / "main.log").read_text()
