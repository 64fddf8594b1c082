"""Sweeps through Hydra's launchers, reproducibility, and detection of corrupt artefacts."""

import json
import subprocess
import sys

import pytest
from conftest import ROOT, make_cfg

from cocktail.io import ArtefactError, load_json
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


def tiny(run_dir, *extra):
    cfg = make_cfg("system=oscillator", "budget=smoke", "eval.num_initial_states=40", "attack=[fgsm]",
                   "attack.fgsm.eps=[0.1]", "distill.steps=100", "mix.total_frames=3200", "switch.total_frames=3200",
                   "verifier=none",  # results.json does not depend on verification
                   *extra)
    run(cfg, run_dir)
    return json.loads((run_dir / "results.json").read_text())


@pytest.mark.slow  # an end-to-end run: `pytest -m 'not slow'` leaves it out
def test_same_config_and_seed_give_the_same_results(tmp_path):
    """Also with A_S and direct in a second process (parallel=true, the default) against one process."""
    a, b = tiny(tmp_path / "a"), tiny(tmp_path / "b", "parallel=false")
    lane_log = (tmp_path / "a" / "main.log").read_text()  # the side lane's own lines
    assert "(side lane) switch:" in lane_log and "(side lane) direct:" in lane_log
    assert (tmp_path / "a" / "evaluate" / "side_lane.json").is_file()  # and half the methods were evaluated there
    assert not (tmp_path / "b" / "evaluate").exists()
    for r in (a, b):
        r.pop("wall_time_s")
        r.pop("machine")
    assert a == b
    c = tiny(tmp_path / "c", "seed=1")
    assert c["methods"]["A_W"] != a["methods"]["A_W"] or c["methods"]["kappa_star"] != a["methods"]["kappa_star"]


@pytest.mark.slow  # an end-to-end run: `pytest -m 'not slow'` leaves it out
def test_corrupt_artefacts_are_reported_by_name(tmp_path):
    tiny(tmp_path)
    best = tmp_path / "mix" / "best.pt"
    best.write_bytes(best.read_bytes()[:64])
    with pytest.raises(ArtefactError, match=r"mix/best\.pt"):
        run(make_cfg("system=oscillator", "budget=smoke", "stage=distill"), tmp_path)
    (tmp_path / "results.json").write_text('{"system": "oscill')
    with pytest.raises(ArtefactError, match="results.json"):
        load_json(tmp_path / "results.json")
    marker = tmp_path / "stages" / "plant.json"
    marker.write_text("{broken")
    with pytest.raises(ArtefactError, match="plant.json"):
        run(make_cfg("system=oscillator", "budget=smoke"), tmp_path)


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
