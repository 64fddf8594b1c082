"""The whole pipeline end to end, through the real command line, at the smoke budget."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import ROOT, SYSTEMS

# threed_release differs from threed by its step function alone (tests/test_systems.py checks it): three runs cover
# every path of the pipeline on torch plants; tests/test_gym.py runs it on a Gymnasium one. tora (an ARCH-COMP
# verification plant, one expert) adds no path: its ODE step and trimmed LQR are tested in test_systems / test_experts
SMOKE_SYSTEMS = [s for s in SYSTEMS if s not in ("threed_release", "tora")]

from cocktail.methods import METHODS as REGISTRY
from cocktail.verify.lipschitz import ROUND_UP

METHODS = {"A_S", "A_W", "A_W_grad", "kappa_D", "kappa_star"}
# the smoke runs here keep every default attack setting, with fewer gradient steps: PGD's and the closed-loop attack's
# were 38 of cartpole's 75 s (the settings and their code paths are what these tests check, not their strength)
SMOKE = ("budget=smoke", "attack.pgd.steps=2", "attack.safety.steps=1", "attack.safety.horizon=2")
# one process each (a side lane's start, torch's import, is most of its cost here); the fault injection below runs
# with the side lane, and tests/test_sweeps.py checks that it changes no result
SERIAL = (*SMOKE, "parallel=false")


def cocktail(*args, cwd=ROOT):
    return subprocess.run([sys.executable, "-m", "cocktail.main", *args], cwd=cwd, capture_output=True, text=True,
                          timeout=600)


_smoke_runs: dict[str, Path] = {}


def smoke_run(system: str, tmp_path_factory) -> Path:
    """One uninterrupted smoke run per system, shared by the tests of this module."""
    if system not in _smoke_runs:
        run_dir = tmp_path_factory.mktemp(f"smoke_{system}") / "run"
        args = [sys.executable, "-m", "cocktail.main", f"system={system}", *SERIAL, f"hydra.run.dir={run_dir}"]
        proc = subprocess.Popen(args, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        if system == "oscillator":  # the same command again while it runs: refused in one line, naming the holder
            deadline = time.monotonic() + 120
            while not (run_dir / ".lock").is_file() and time.monotonic() < deadline:
                time.sleep(0.05)
            second = cocktail(f"system={system}", *SERIAL, f"hydra.run.dir={run_dir}")
            assert second.returncode == 1 and f"is in use by process {proc.pid}" in second.stderr, second.stderr
            assert "Traceback" not in second.stderr
        _, stderr = proc.communicate(timeout=600)
        assert proc.returncode == 0, stderr[-3000:]
        _smoke_runs[system] = run_dir
    return _smoke_runs[system]


@pytest.mark.slow  # an end-to-end run: `pytest -m 'not slow'` leaves it out
@pytest.mark.parametrize("system", SMOKE_SYSTEMS)
def test_smoke_pipeline_end_to_end(system, tmp_path_factory):
    run_dir = smoke_run(system, tmp_path_factory)
    results = json.loads((run_dir / "results.json").read_text())
    assert results["system"] == system and results["seed"] == 0
    experts = {m for m in results["methods"] if m.startswith("expert:")}
    assert len(experts) == 2 and METHODS <= set(results["methods"])
    attacks = [f"{a}@{e}" for a in ("noise", "fgsm", "pgd", "safety") for e in ("0.1", "0.15")]
    assert results["attacks"] == attacks
    tradeoff = results["robust_distillation"]  # kappa*'s strength, chosen on validation clean and under attack
    assert set(tradeoff["kappa_D_worst"]) == {"0.1", "0.15"} and tradeoff["strength"] in [
        t["strength"] for t in tradeoff["tried"]]
    bound = results["saveable"]["safe_rate"]  # the proof's bound on any controller, so on every method, attacked too
    for name, entry in results["methods"].items():
        for setting in ["clean", *attacks]:
            assert 0.0 <= entry[setting]["safe_rate"] <= bound + 1e-6  # S_r is a float32 mean
            assert entry[setting]["energy"] is None or entry[setting]["energy"] >= 0
        mixture = name in REGISTRY and REGISTRY[name].extra["kind"] == "mixture"  # A_S, A_W, A_W∇
        assert (entry["lipschitz"]["spectral_product"] is None) == (mixture or "polynomial" in name)
    for method in ["A_S", "A_W", "A_W_grad", "kappa_D", "kappa_star", *(m.replace(":", "_") for m in experts)]:
        assert (run_dir / "controllers" / f"{method}.onnx").is_file()
        assert (run_dir / "controllers" / f"{method}.pt").is_file()
    assert (run_dir / "results.md").read_text().startswith(f"# Results: {system}")
    written = [p.relative_to(run_dir).as_posix() for p in run_dir.rglob("*") if p.is_file()]
    assert [p for p in written if not owned(p)] == []  # every file is one a stage (or the scheduler) declares
    assert (run_dir / "figures" / "attack_control.png").stat().st_size > 1000
    assert (run_dir / "figures" / "phase_kappa_star.png").stat().st_size > 1000
    assert any((run_dir / "tensorboard").rglob("events.out.tfevents.*"))
    assert (run_dir / "distill" / "buffer.pt").is_file()
    verification = json.loads((run_dir / "verification.json").read_text())
    for student in ("kappa_D", "kappa_star"):
        v = verification["controllers"][student]
        assert v["reach"]["verdict"] in ("Safe", "Unsafe", "Unknown")
        lip = v["lipschitz"]  # the certified bound is rounded up by a relative ROUND_UP (a linear kappa* meets the product)
        assert lip["sampled_lower_X0"] <= lip["certified_local_X0"] <= lip["spectral_product"] * (1 + ROUND_UP)
        assert v["bernstein"]["epsilon"] > 0
        assert ("area_fraction_of_X" in v["invariant"]) == (system != "cartpole")
        c = v["certified"]  # verifier=all: the certified safe rate, clean and at eps 0.05, with the share in Table I
        assert 0 <= c["under_attack"]["0.05"]["certified_fraction_of_X0"] <= c["certified_fraction_of_X0"] <= 1
        # the stage's time for the certified verifier counts its attack budgets too (they can cost more than the proof)
        assert c["total_time_s"] == pytest.approx(c["time_s"] + sum(a["time_s"] for a in c["under_attack"].values()))
    if system == "cartpole":  # refine.linear, refine.lqr_network: the candidates chosen with their certified shares
        card = json.loads((run_dir / "refine" / "card.json").read_text())
        if any("certified" in c["validation"] for c in card["candidates"].values()):  # refine read the verifier's cells
            refine_read = json.loads((run_dir / "stages" / "refine.json").read_text())["reads"]
            assert refine_read["verifier.certified.cells"] == json.loads(
                (run_dir / "stages" / "config.json").read_text())["verifier.certified.cells"]
        assert set(card["candidates"]) == {"network", "linear", "lqr_network"}
        assert card["selected"].endswith((", network", ", linear", ", lqr_network"))
        from cocktail.metrics import equally_safe

        validation = {n: c["validation"] for n, c in card["candidates"].items()}
        certified = [n for n, v in validation.items() if "certified" in v]  # only where the proof had to decide
        assert certified == (list(validation) if len(equally_safe(validation)) > 1 else [])
    assert "S_r certified (%)" in (run_dir / "results.md").read_text()
    assert "certified under attack @0.05" in (run_dir / "results.md").read_text()

    if system == "oscillator":  # every exported single network verifies; a mixture is refused with the reason
        from cocktail.io import ArtefactError
        from cocktail.verify.readers import load_layers

        for path in sorted((run_dir / "controllers").iterdir()):
            if path.stem in REGISTRY and REGISTRY[path.stem].extra["kind"] == "mixture":  # A_W, A_S, A_W∇
                with pytest.raises(ArtefactError, match="mixture"):
                    load_layers(path)
            elif "polynomial" not in path.stem:
                assert load_layers(path), path
        assert json.loads((run_dir / "results.json").read_text())["selected"]["A_W"]

    if system == "oscillator":  # a re-run into the same run dir reuses every finished stage
        before = (run_dir / "results.json").stat().st_mtime_ns
        again = cocktail(f"system={system}", *SERIAL, f"hydra.run.dir={run_dir}")
        assert again.returncode == 0, again.stderr[-3000:]
        reused = (again.stdout + again.stderr).count("finished in an earlier run, reused")
        assert reused == 10  # plant, switch, mix, distill, refine, direct, evaluate, export, verify, report
        assert (run_dir / "results.json").stat().st_mtime_ns == before
        log = (run_dir / "main.log").read_text().splitlines()  # the refused second process wrote no stage's lines
        assert sum("mix: best PPO iterate" in line for line in log) == 1
        # what a stage re-run may change follows from what each stage read: the selection's level is refused,
        # naming the first stage that read it; the verifier's settings were read by no stage before verify
        refused = cocktail(f"system={system}", *SERIAL, "stage=evaluate", "eval.same_safety_level=0.2",
                           f"hydra.run.dir={run_dir}")
        assert refused.returncode == 1 and "stage plant read eval.same_safety_level (0.05 -> 0.2)" in refused.stderr
        stages = ("plant", "switch", "mix", "distill", "refine", "direct", "evaluate", "export")
        read = {stage: json.loads((run_dir / "stages" / f"{stage}.json").read_text())["reads"] for stage in stages}
        assert read["mix"]["eval.same_safety_level"] == 0.05 and read["distill"]["distill.steps"] > 0
        assert not any(key.startswith("verifier") for r in read.values() for key in r)


def owned(relative: str) -> bool:
    import fnmatch

    from cocktail.context import STAGES
    from cocktail.layout import SCHEDULER_FILES
    from cocktail.stages import stage_plant  # noqa: F401 (declares the stages)

    return any(spec.owns(relative) for spec in STAGES.values()) or any(
        fnmatch.fnmatch(relative, pattern) for pattern in SCHEDULER_FILES)


def results_without_timings(path: Path) -> dict:
    results = json.loads(path.read_text())
    results.pop("wall_time_s", None)
    results.pop("machine", None)
    return results


@pytest.mark.slow  # an end-to-end run: `pytest -m 'not slow'` leaves it out
def test_sigkill_in_every_stage_then_resume_gives_the_uninterrupted_results(tmp_path, tmp_path_factory):
    """Fault injection: SIGKILL (no cleanup, no atexit) shortly after each stage's marker appears, i.e. inside the
    next stage (PPO, DAgger, refinement and evaluation are all cut mid-way), restarting the same command each time."""
    reference = smoke_run("oscillator", tmp_path_factory)
    run_dir = tmp_path / "run"
    command = [sys.executable, "-m", "cocktail.main", "system=oscillator", *SMOKE, f"hydra.run.dir={run_dir}"]
    killed_in = []
    for after in ("switch", "mix", "distill", "refine", "direct"):
        proc = subprocess.Popen(command, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        marker = run_dir / "stages" / f"{after}.json"
        deadline = time.monotonic() + 300
        while not marker.is_file() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(0.3)
        if proc.poll() is None:
            proc.send_signal(signal.SIGKILL)
            killed_in.append(after)
        proc.wait()
    assert len(killed_in) >= 4, killed_in  # the kills landed before the run could finish
    final = cocktail("system=oscillator", *SMOKE, f"hydra.run.dir={run_dir}")
    assert final.returncode == 0, final.stderr[-3000:]
    assert results_without_timings(run_dir / "results.json") == results_without_timings(reference / "results.json")


def test_print_config():
    proc = cocktail("--cfg", "job", "system=cartpole")
    assert proc.returncode == 0, proc.stderr
    assert "name: cartpole" in proc.stdout and "ddpg_a:" in proc.stdout


def test_bad_value_fails_at_start_up_naming_the_key(tmp_path):
    proc = cocktail("system.tau=-1", f"hydra.run.dir={tmp_path}")
    assert proc.returncode == 1 and "system.tau" in proc.stderr
    assert "Traceback" not in proc.stderr and "cocktail.main: error: system.tau" in proc.stderr


def test_the_reach_box_can_be_given_on_the_command_line_for_any_plant(tmp_path):
    proc = cocktail("--cfg", "job", "system=cartpole",
                    "verifier.reach.init={low: [0, 0, 0, 0], high: [0.01, 0.01, 0.01, 0.01]}")
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "0.01" in proc.stdout


@pytest.mark.slow  # an end-to-end run: `pytest -m 'not slow'` leaves it out
def test_user_plant_whole_pipeline(tmp_path):
    example = ROOT / "docs" / "examples" / "user_plant"
    proc = subprocess.run(
        [sys.executable, "-m", "cocktail.main", "--config-dir", "conf", "system=pendulum", "expert=[lqr]",
         *SERIAL, f"hydra.run.dir={tmp_path}"],
        cwd=example, env={**os.environ, "PYTHONPATH": str(example)}, capture_output=True, text=True,
        timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    results = json.loads((tmp_path / "results.json").read_text())
    assert results["system"] == "pendulum"
    assert {"expert:lqr", "A_W", "A_W_grad", "kappa_D", "kappa_star", "direct"} == set(results["methods"])
    assert json.loads((tmp_path / "stages" / "switch.json").read_text())["skipped"]
    assert "not found" not in (tmp_path / "main.log").read_text()  # A_S was skipped on purpose: nothing is missing


def test_unknown_option_lists_the_existing_ones():
    proc = cocktail("expert=[doesnotexist,lqr]", "--cfg", "job")
    assert proc.returncode == 1 and "Traceback" not in proc.stderr
    assert "there is no expert 'doesnotexist'" in proc.stderr and "paper_a, paper_b" in proc.stderr


def test_group_options_are_looked_up_in_every_config_dir():
    from cocktail.cli import check_group_options
    from cocktail.config import ConfigError

    user_conf = str(ROOT / "docs" / "examples" / "user_plant" / "conf")
    check_group_options(["--config-dir", user_conf, "system=pendulum", "expert=[lqr]"])
    check_group_options([f"hydra.searchpath=[file://{user_conf}]", "-m", "system=pendulum,oscillator"])
    options = "cartpole, double_pendulum, gym_pendulum, inverted_double_pendulum, inverted_pendulum, oscillator"
    with pytest.raises(ConfigError, match=f"no system .pendulum.; the options are {options}"):
        check_group_options(["-m", "system=oscillator,pendulum"])


def test_help_is_the_projects_own():
    proc = cocktail("--help")
    assert proc.returncode == 0
    assert "python -m cocktail.verify" in proc.stdout and "S_r = share of initial states" in proc.stdout
    assert "expert: ddpg_a" in proc.stdout and "powered by Hydra" not in proc.stdout


def test_the_verifier_starts_without_importing_torchrl():
    """python -m cocktail.verify needs no env: TorchRL and TensorDict (about 2 s) and matplotlib load only where used."""
    probe = ("import sys, cocktail.verify.__main__, cocktail.verify.archcomp, cocktail.verify.reachnn; "
             "print(sorted(m for m in ('torchrl', 'tensordict', 'matplotlib') if m in sys.modules))")
    proc = subprocess.run([sys.executable, "-c", probe], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0 and proc.stdout.strip() == "[]", proc.stdout + proc.stderr[-2000:]


def test_the_command_line_parses_without_importing_torch():
    """--help and --cfg answer in about a second: the pipeline, and torch (5 s to import), load only to run it."""
    probe = "import sys, cocktail.main; print(sorted(m for m in ('torch', 'matplotlib') if m in sys.modules))"
    proc = subprocess.run([sys.executable, "-c", probe], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0 and proc.stdout.strip() == "[]", proc.stdout + proc.stderr[-2000:]
