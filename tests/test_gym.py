"""Gymnasium plants and experts trained elsewhere (Stable-Baselines3, TorchRL, ONNX): the plant steps as the env
itself does, the experts act as their own libraries say, and every bad input is named in one line."""

import json
import os
import subprocess
import sys

import gymnasium
import numpy as np
import onnx
import pytest
import torch
from conftest import GYM_SYSTEMS, ROOT, make_cfg
from omegaconf import OmegaConf
from torch import nn

from cocktail.closed_loop import NotDifferentiable, check_differentiable
from cocktail.config import ConfigError
from cocktail.experts import build_experts
from cocktail.experts.imported import OnnxRuntimeController, onnx_expert, sb3_expert, torchrl_expert
from cocktail.io import ArtefactError
from cocktail.nets import as_layers
from cocktail.systems import make_plant, sample_box
from cocktail.validate import validate
from cocktail.verify.lipschitz import spectral_product

EXAMPLE = ROOT / "docs" / "examples" / "user_env"


def plant_of(system: str, *overrides: str, batch: int = 64):
    cfg = make_cfg(f"system={system}", *overrides)
    validate(cfg)
    return cfg, make_plant(cfg.system, cfg.reward, batch_size=batch)


@pytest.mark.parametrize("system", GYM_SYSTEMS)
def test_the_plant_steps_as_the_env_itself_from_the_same_state(system):
    cfg, plant = plant_of(system)
    env = gymnasium.make(cfg.system.gym.id, **cfg.system.gym.kwargs).unwrapped
    env.reset(seed=0)
    g = torch.Generator().manual_seed(3)
    s = sample_box(plant.init_low, plant.init_high, 16, g).double()
    u = sample_box(plant.u_low, plant.u_high, 16, g).double()
    got = plant.next_state(s, u)
    mujoco = hasattr(env, "model")
    for i in range(16):  # the env's own step, through its public API, from the same state
        if mujoco:
            env.set_state(s[i, :env.model.nq].numpy(), s[i, env.model.nq:].numpy())
            env.step(u[i].numpy())
            want = np.concatenate([env.data.qpos, env.data.qvel])
        else:
            env.state = s[i].numpy().copy()
            env.step(u[i].numpy())
            want = env.state
        np.testing.assert_allclose(got[i].numpy(), want, atol=1e-9, rtol=0)
    if mujoco:
        assert plant.dynamics.rollout is not None  # the batched MuJoCo path, checked against the env, is in use


@pytest.mark.parametrize("system", GYM_SYSTEMS)
def test_shipped_experts_act_as_their_own_libraries_say(system):
    from stable_baselines3 import SAC, TD3

    cfg, plant = plant_of(system)
    experts = build_experts(cfg.expert, plant)
    shipped = [name for name, e in cfg.expert.items() if e.kind == "sb3"]
    assert shipped
    for name in shipped:
        obs = plant.observe(sample_box(plant.init_low, plant.init_high, 32, torch.Generator().manual_seed(1)))
        model = {"sb3_sac": SAC, "sb3_td3": TD3}[name].load(cfg.expert[name].path, device="cpu")
        want, _ = model.predict(obs.numpy(), deterministic=True)  # SB3's own path: numpy in, scaled action out
        actor = experts[name]
        np.testing.assert_allclose(actor(obs).detach().numpy(), want, atol=1e-5)
        # its L is read from its weights: the layers are the network it runs
        layers = as_layers(actor)
        torch.testing.assert_close(nn.Sequential(*layers)(obs.double()).float(), actor(obs).detach(), atol=1e-5,
                                   rtol=0)
        assert spectral_product(layers) > 0
        obs.requires_grad_(True)
        (grad,) = torch.autograd.grad(actor(obs).sum(), obs)  # differentiable: attacks and A_W's export go through it
        assert torch.isfinite(grad).all() and grad.abs().sum() > 0


def test_the_lqr_of_a_black_box_comes_from_its_central_differences():
    cfg, plant = plant_of("gym_pendulum")
    A, B = plant.linearize()
    dt, g_l, ml2 = 0.05, 15.0, 3.0  # Pendulum-v1: theta_dd = 3 g / (2 l) sin(theta) + 3 / (m l^2) u, semi-implicit
    want_A = torch.tensor([[1 + g_l * dt**2, dt], [g_l * dt, 1.0]])
    want_B = torch.tensor([[ml2 * dt**2], [ml2 * dt]])
    torch.testing.assert_close(A, want_A, atol=1e-5, rtol=0)
    torch.testing.assert_close(B, want_B, atol=1e-5, rtol=0)
    lqr = build_experts(OmegaConf.create({"lqr": dict(cfg.expert.lqr)}), plant)["lqr"]
    # it reads (cos, sin, theta_dot); on the observation of s it is the state LQR's u = -K s to first order
    s = torch.tensor([[0.01, -0.02]])
    from cocktail.experts import lqr_gain

    K = torch.from_numpy(lqr_gain(A.double().numpy(), B.double().numpy(), np.eye(2), np.eye(1))).float()
    torch.testing.assert_close(lqr(plant.observe(s)), -s @ K.T, atol=1e-5, rtol=0)


def test_a_black_box_plant_skips_what_needs_its_gradients_with_the_reason():
    from cocktail.attacks import runnable
    from cocktail.verify.run import not_applicable

    cfg, plant = plant_of("inverted_pendulum")
    with pytest.raises(NotDifferentiable, match="Gymnasium env"):
        check_differentiable(plant)
    kept, skipped = runnable(cfg.attack, plant)
    assert set(skipped) == {"safety"} and "Gymnasium env" in skipped["safety"] and "fgsm" in kept
    assert "Gymnasium env" in not_applicable("certified", plant) and not_applicable("lipschitz", plant) is None
    _, mapped = plant_of("gym_pendulum")
    assert "observations" in not_applicable("lipschitz", mapped)


def test_a_torchrl_actor_and_an_onnx_graph_are_experts(tmp_path):
    from tensordict.nn import TensorDictModule
    from torchrl.modules import MLP

    mlp = MLP(in_features=2, out_features=1, num_cells=[8], activation_class=nn.Tanh)
    path = tmp_path / "actor.pt"
    torch.save(TensorDictModule(mlp, in_keys=["observation"], out_keys=["action"]), path)
    with pytest.raises(ArtefactError, match="trusted=true"):  # a pickle: only on the user's word
        torchrl_expert(path)
    expert = torchrl_expert(path, trusted=True)
    x = torch.randn(5, 2)
    torch.testing.assert_close(expert(x), mlp(x))
    torch.testing.assert_close(nn.Sequential(*as_layers(expert))(x.double()).float(), mlp(x), atol=1e-6, rtol=0)
    torch.save({"not": "an actor"}, tmp_path / "dict.pt")
    with pytest.raises(ArtefactError, match="not a TorchRL actor"):
        torchrl_expert(tmp_path / "dict.pt", trusted=True)
    # an ONNX graph that is not a feed-forward network still runs, in onnxruntime, without gradients

    class Wavy(nn.Module):
        def forward(self, s):
            return torch.sin(s[:, :1]) * 2

    wavy = tmp_path / "wavy.onnx"
    torch.onnx.export(Wavy(), (torch.zeros(2, 2),), wavy, input_names=["state"], output_names=["u"],
                      dynamic_axes={"state": {0: "batch"}}, dynamo=False)
    onnx.checker.check_model(onnx.load(wavy))
    runtime = onnx_expert(wavy)
    assert isinstance(runtime, OnnxRuntimeController) and not runtime.differentiable
    torch.testing.assert_close(runtime(x), torch.sin(x[:, :1]) * 2, atol=1e-6, rtol=0)


@pytest.mark.parametrize("override, message", [
    ("system.gym.id=NoSuchEnv-v0", "system.gym.id: 'NoSuchEnv-v0'"),
    ("system.gym.id=no_such_module:Env", "system.gym.id: cannot import 'no_such_module:Env'"),
    ("system.gym.id=CartPole-v1", "Discrete action space"),
    ("system.observation=null system.attack_scale=null", "give system.observation"),
    ("system.gym.state=mujoco", "cannot be set to a state as 'mujoco'"),
    ("system.tau=0.1", "system.tau: Pendulum-v1 steps 0.05 s at a time"),
])
def test_bad_gym_plants_are_named_in_one_line(override, message):
    cfg = make_cfg("system=gym_pendulum", *override.split())
    with pytest.raises(ConfigError, match=message.replace("(", r"\(").replace(")", r"\)")) as e:
        validate(cfg)
    assert "\n" not in str(e.value)


def test_an_env_that_cannot_be_set_to_a_state_and_a_zip_of_another_size_are_refused(tmp_path, monkeypatch):
    module = tmp_path / "stateless_env.py"
    module.write_text("import gymnasium, numpy as np\n"
                      "class Opaque(gymnasium.Env):\n"
                      "    observation_space = gymnasium.spaces.Box(-1, 1, (2,))\n"
                      "    action_space = gymnasium.spaces.Box(-1, 1, (1,))\n"
                      "    def reset(self, *, seed=None, options=None):\n"
                      "        return np.zeros(2), {}\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    cfg = make_cfg("system=gym_pendulum", "system.gym.id=stateless_env:Opaque", "system.observation=null",
                   "system.attack_scale=null")
    with pytest.raises(ConfigError, match="Opaque cannot be set to a state"):
        validate(cfg)
    _, plant = plant_of("inverted_pendulum")
    with pytest.raises(ArtefactError, match=r"observes \(3,\), the plant gives \(4,\)"):
        sb3_expert(ROOT / "cocktail" / "zoo" / "gym_pendulum" / "sb3_sac.zip", plant.obs_dim, plant.control_dim)
    (tmp_path / "junk.zip").write_bytes(b"not a zip")
    with pytest.raises(ArtefactError, match="not a Stable-Baselines3 zip"):
        sb3_expert(tmp_path / "junk.zip", 4, 1)


@pytest.mark.slow  # an end-to-end run: `pytest -m 'not slow'` leaves it out
def test_user_env_example_runs_the_whole_pipeline_with_its_own_sb3_expert(tmp_path):
    """docs/user_env.md: the user's env class and config dir, an SB3 expert the example trains, no package edit."""
    env = {**os.environ, "PYTHONPATH": str(EXAMPLE)}
    zip_path = tmp_path / "td3.zip"
    train = subprocess.run([sys.executable, "-m", "my_envs.train_expert", "--steps", "300", "--out", str(zip_path)],
                           cwd=EXAMPLE, env=env, capture_output=True, text=True, timeout=300)
    assert train.returncode == 0, train.stderr[-2000:]
    run = tmp_path / "run"
    proc = subprocess.run([sys.executable, "-m", "cocktail.main", "--config-dir", "conf", "system=segway",
                           f"expert.td3.path={zip_path}", "budget=smoke", "parallel=false",
                           f"hydra.run.dir={run}"],
                          cwd=EXAMPLE, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    results = json.loads((run / "results.json").read_text())
    assert {"expert:td3", "expert:lqr", "A_S", "A_W", "kappa_D", "kappa_star"} == set(results["methods"])
    assert "Gymnasium env" in results["attacks_skipped"]["safety"]
    refine = json.loads((run / "refine" / "card.json").read_text())  # no gradient: CMA-ES refines kappa*
    assert "Gymnasium env" in refine["why_gradient_free"] and refine["generations"] == 2
    # the refined mean was vetted against kappa_D's worst case under attack on validation, at every budget
    assert set(refine["kappa_D_worst"]) == {"0.1", "0.15"} and "refused_less_robust" in refine
    assert refine["cost_attack"] == {"attack": "pgd", "eps": 0.1, "weight": 1.0}  # the cost saw an attack too
    distilled = json.loads((run / "distill" / "kappa_star.json").read_text())["training"]["kappa_D_worst"]
    assert refine["kappa_D_worst"] == {eps: m["safe_rate"] for eps, m in distilled.items()}  # the distillation's floor
    assert [h["generation"] for h in refine["history"]] == [0, 1, 2]
    assert "Gymnasium env" in json.loads((run / "stages" / "direct.json").read_text())["skipped"]
    verified = json.loads((run / "verification.json").read_text())["controllers"]["kappa_star"]
    assert "Gymnasium env" in verified["certified"]["not_verifiable"] and "spectral_product" in verified["lipschitz"]
    assert (run / "controllers" / "A_W.onnx").is_file()  # a mixture of an SB3 actor and the LQR exports
    assert "not found" not in (run / "main.log").read_text()  # what is skipped is skipped on purpose
    # the exported ONNX files, re-simulated in the env itself (TorchRL's GymWrapper, the env's own state API and
    # observations, none of Cocktail's plant code) from the evaluation states, give results.json's numbers
    resim = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "resimulate.py"), str(run), "--states", "0"],
                           cwd=EXAMPLE, env=env, capture_output=True, text=True, timeout=300)
    assert resim.returncode == 0, resim.stderr[-2000:]
    again = json.loads((run / "resimulation.json").read_text())["controllers"]
    assert set(again) == {m.replace("expert:", "expert_") for m in results["methods"]}
    for method, entry in results["methods"].items():
        redone = again[method.replace("expert:", "expert_")]
        assert redone["safe_rate"] == pytest.approx(entry["clean"]["safe_rate"], abs=1e-6), method
        if entry["clean"]["energy"] is None:  # no safe trajectory: no energy
            assert redone["energy"] is None, method  # null in standard JSON
        else:
            assert redone["energy"] == pytest.approx(entry["clean"]["energy"], rel=1e-3), method
