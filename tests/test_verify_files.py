"""Controller files into the verifiers: ONNX, checkpoints and POLAR read back exactly; the verify stage and its command line."""

import pytest
import torch
from conftest import job, make_cfg

from cocktail.export import export_controller
from cocktail.io import ArtefactError
from cocktail.nets import MLPController, MLPSpec, as_layers
from cocktail.systems import ControlSystem
from cocktail.verify.bounds import forward
from cocktail.verify.readers import load_layers
from cocktail.verify.run import verify_controllers


def test_verify_an_onnx_file_end_to_end(tmp_path):
    cfg = make_cfg("system=threed", "verifier=all", f"verifier.path={tmp_path / 'controllers' / 'k.onnx'}",
                   "verifier.bernstein.max_partitions=64", "verifier.certified.cells=3", "verifier.certified.max_splits=0")
    plant = ControlSystem(cfg.system, batch_size=1)
    torch.manual_seed(0)
    net = MLPController(MLPSpec(3, 1, [10]))
    with torch.no_grad():
        net.net[-1].weight.mul_(0.1)
    export_controller("k", net, cfg, plant, tmp_path)
    onnx_layers = load_layers(tmp_path / "controllers" / "k.onnx")
    x = torch.rand(50, 3, dtype=torch.float64) - 0.5
    torch.testing.assert_close(forward(onnx_layers, x), forward(as_layers(net), x), atol=1e-6, rtol=0)
    out = verify_controllers(cfg, tmp_path)
    r = out["controllers"]["k"]
    assert set(r) == {"lipschitz", "bernstein", "reach", "invariant", "certified"}
    assert set(r["certified"]["under_attack"]) == {"0.05"}  # verifier=all: clean and under attack
    assert r["reach"]["verdict"] in ("Safe", "Unsafe", "Unknown")
    assert (tmp_path / "verification.json").is_file() and (tmp_path / "figures" / "reach_k.png").is_file()


def test_verify_command_line_on_an_onnx_file(tmp_path):
    import subprocess
    import sys

    from conftest import ROOT

    cfg = make_cfg("system=oscillator")
    plant = ControlSystem(cfg.system, batch_size=1)
    torch.manual_seed(0)
    export_controller("student", MLPController(MLPSpec(2, 1, [8])), cfg, plant, tmp_path)
    proc = subprocess.run(
        [sys.executable, "-m", "cocktail.verify", "system=oscillator", "verifier=reach",
         f"verifier.path={tmp_path / 'controllers' / 'student.onnx'}", "verifier.reach.steps=5",
         "verifier.reach.init={low: [0.1, 0.1], high: [0.12, 0.12]}", f"hydra.run.dir={tmp_path / 'run'}"],
        cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    out = (tmp_path / "run" / "verification.json").read_text()
    assert '"verdict"' in out and '"steps": 5' in out
    assert "  reach: verdict " in proc.stdout and f"written: {tmp_path / 'run' / 'verification.json'}" in proc.stdout
    assert (tmp_path / "run" / "verify.log").is_file() and not (tmp_path / "run" / "__main__.log").exists()


def test_an_op_the_verifier_cannot_enclose_is_reported_not_raised(tmp_path):
    from cocktail.verify.run import verify_layers

    cfg = make_cfg("system=oscillator", "system.dynamics=conftest.log1p_oscillator", "verifier=all",
                   "verifier.invariant.cells=8", "verifier.reach.samples=100", "verifier.bernstein.max_partitions=4",
                   "verifier.certified.cells=2")
    plant = ControlSystem(cfg.system, batch_size=1)
    torch.manual_seed(0)
    layers = as_layers(MLPController(MLPSpec(2, 1, [8])))
    out = verify_layers(layers, plant, cfg.verifier, job(cfg, plant, tmp_path))
    assert "log1p is not supported on affine forms" in out["reach"]["not_verifiable"]
    assert "log1p" in out["invariant"]["not_verifiable"] and "log1p" in out["certified"]["not_verifiable"]
    assert out["lipschitz"]["spectral_product"] > 0  # the verifiers that need no plant still run


@pytest.mark.parametrize("output", ["linear", "tanh"])
def test_polar_round_trip_matches_the_controller(output, tmp_path):
    from cocktail.verify.polar import read_polar, write_polar

    torch.manual_seed(0)
    spec = MLPSpec(3, 1, [16, 8], "tanh", output=output, out_scale=[10.0] if output == "tanh" else None)
    net = MLPController(spec)
    path = write_polar(as_layers(net), tmp_path / "k.polar")
    lines = path.read_text().split("\n")
    if output == "linear":
        assert lines[:8] == ["3", "1", "2", "16", "8", "tanh", "tanh", "Affine"]
    else:  # u_max * tanh(.): the scaling is one more (1-wide, affine) layer
        assert lines[:10] == ["3", "1", "3", "16", "8", "1", "tanh", "tanh", "tanh", "Affine"]
    layers = load_layers(path)  # any non-.onnx/.pt file is read as POLAR
    s = torch.rand(200, 3) - 0.5
    torch.testing.assert_close(forward(layers, s.double()).float(), net(s).detach(), atol=1e-5, rtol=0)
    assert read_polar(path)[0].in_features == 3
    (tmp_path / "bad.polar").write_text("3\n1\n")
    with pytest.raises(ArtefactError, match="truncated"):
        read_polar(tmp_path / "bad.polar")


@pytest.mark.parametrize("system", ["oscillator", "cartpole"])
def test_every_exported_network_or_linear_expert_file_verifies(system, tmp_path):
    """The exported lqr expert (ONNX has a Neg) and an MLP read back as the function they compute, from the .onnx,
    the .pt and the .polar; a polynomial is refused with the reason, not called a mixture."""
    from cocktail.experts import build_experts

    cfg = make_cfg(f"system={system}", "expert=[lqr,ddpg_a]")
    plant = ControlSystem(cfg.system, batch_size=1)
    experts = build_experts(cfg.expert, plant)
    x = (torch.rand(64, plant.state_dim, dtype=torch.float64) - 0.5) * 0.4
    for name, expert in experts.items():
        export_controller(f"expert_{name}", expert, cfg, plant, tmp_path)
        want = expert(x.float()).double()
        for suffix in (".onnx", ".pt", ".polar"):
            layers = load_layers(tmp_path / "controllers" / f"expert_{name}{suffix}")
            torch.testing.assert_close(forward(layers, x), want, atol=1e-4, rtol=1e-5, msg=f"{name}{suffix}")
    cfg_poly = make_cfg("system=threed", "expert=[polynomial_threed]")
    plant3 = ControlSystem(cfg_poly.system, batch_size=1)
    poly = build_experts(cfg_poly.expert, plant3)["polynomial_threed"]
    export_controller("expert_polynomial_threed", poly, cfg_poly, plant3, tmp_path)
    with pytest.raises(ArtefactError, match="not one feed-forward network .*polynomial"):
        load_layers(tmp_path / "controllers" / "expert_polynomial_threed.pt")


def test_a_corrupt_or_wrongly_shaped_file_is_refused_before_a_second_process_starts(tmp_path, monkeypatch):
    """With parallel=true and a grid worth splitting, every file is read and checked first: the user sees the error
    naming the file, and no proof (in either process) has begun."""
    import cocktail.verify.run as run

    def no_lane(*args, **kwargs):
        raise AssertionError("a second process was started for a file that cannot be verified")

    monkeypatch.setattr(run, "SideLane", no_lane)
    monkeypatch.setattr(run, "lanes_available", lambda: True)
    bad = tmp_path / "bad.onnx"
    bad.write_text("not an onnx file")
    cfg = make_cfg("system=oscillator", "verifier=certified", "parallel=true", f"verifier.path={bad}")
    with pytest.raises(ArtefactError, match="bad.onnx cannot be read"):
        verify_controllers(cfg, tmp_path)
    plant = ControlSystem(make_cfg("system=threed").system, batch_size=1)
    export_controller("three", MLPController(MLPSpec(3, 1, [4])), make_cfg("system=threed"), plant, tmp_path)
    cfg = make_cfg("system=oscillator", "verifier=certified", "parallel=true",
                   f"verifier.path={tmp_path / 'controllers' / 'three.onnx'}")
    with pytest.raises(ArtefactError, match="expects 3 inputs, but plant oscillator has 2 states"):
        verify_controllers(cfg, tmp_path)
    assert not (tmp_path / "verify").exists() and not (tmp_path / "verification.json").exists()


def test_verifying_nothing_is_an_error_and_a_second_verifier_keeps_the_firsts_results(tmp_path):
    cfg = make_cfg("system=oscillator", "verifier=lipschitz", "parallel=false")
    with pytest.raises(ArtefactError, match="nothing to verify"):
        verify_controllers(cfg, tmp_path)
    assert not (tmp_path / "verification.json").exists()
    torch.manual_seed(0)
    for name in ("kappa_D", "kappa_star"):
        MLPController(MLPSpec(2, 1, [8])).save(tmp_path / "distill" / f"{name}.pt")
    first = verify_controllers(cfg, tmp_path)["controllers"]
    assert set(first) == {"kappa_D", "kappa_star"} and set(first["kappa_D"]) == {"lipschitz"}
    second = make_cfg("system=oscillator", "verifier=certified", "verifier.certified.cells=8",
                      "verifier.certified.max_splits=0", "verifier.certified.eps=[]", "verifier.invariant.cells=8",
                      "parallel=true")  # half of X0's cells proved in a second process
    merged = verify_controllers(second, tmp_path)
    assert (tmp_path / "verify" / "side_lane" / "kappa_D.pt").is_file()  # the second process proved its share
    assert merged["kinds"] == ["certified", "lipschitz"]
    for name in ("kappa_D", "kappa_star"):
        assert set(merged["controllers"][name]) == {"lipschitz", "certified"}
        assert merged["controllers"][name]["lipschitz"] == first[name]["lipschitz"]


def test_the_parts_of_X0_proved_in_two_processes_give_the_results_of_one(tmp_path):
    """parallel=true: the side lane proves every other part of X0 (clean and under attack); the verify stage's
    results and partition files are those of one process, box for box."""
    from cocktail.io import load_torch

    settings = ("system=oscillator", "verifier=certified", "verifier.certified.cells=8", "verifier.certified.max_splits=3",
                "verifier.invariant.cells=8", "verifier.certified.eps=[0.05]")
    linear = MLPController(MLPSpec(2, 1, []))  # u = -2 x - 3 v: certified from part of X0, clean and attacked
    with torch.no_grad():
        linear.net[0].weight.copy_(torch.tensor([[-2.0, -3.0]]))
        linear.net[0].bias.zero_()
    files = {}
    for run, parallel in (("one", "false"), ("two", "true")):
        cfg = make_cfg(*settings, f"parallel={parallel}")
        linear.save(tmp_path / run / "distill" / "kappa_star.pt")
        out = verify_controllers(cfg, tmp_path / run)["controllers"]["kappa_star"]["certified"]
        files[run] = [load_torch(out["partition_file"]), load_torch(out["under_attack"]["0.05"]["partition_file"])]
        for entry in (out, out["under_attack"]["0.05"]):
            entry.pop("partition_file"), entry.pop("time_s")
        out.pop("total_time_s")
        files[run].append(out)
    assert (tmp_path / "two" / "verify" / "side_lane" / "kappa_star.pt").is_file()  # the second process's parts
    assert not (tmp_path / "one" / "verify" / "side_lane").exists()
    assert files["one"][2] == files["two"][2] and 0 < files["one"][2]["under_attack"]["0.05"]["certified_fraction_of_X0"]
    for one, two in zip(files["one"][:2], files["two"][:2]):
        for key in ("boxes_low", "boxes_high", "certified", "falsified", "counterexample_paths"):
            assert torch.equal(one[key], two[key]), key
