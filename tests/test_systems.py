import math
import sys

import numpy as np
import pytest
import torch
from conftest import ROOT, SYSTEMS, make_cfg
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

from cocktail.systems import ControlSystem


def plant(system: str, batch: int = 4, seed: int = 0, *overrides: str) -> ControlSystem:
    cfg = make_cfg(f"system={system}", *overrides)
    return ControlSystem(cfg.system, batch_size=batch, reward=cfg.reward, seed=seed)


def step_from(env: ControlSystem, states, controls):
    td = env.reset(TensorDict({"state": torch.tensor(states, dtype=torch.float32)}, batch_size=env.batch_size), set_state=True)
    td["action"] = torch.tensor(controls, dtype=torch.float32)
    return env.step(td)["next"]


@pytest.mark.parametrize("system", SYSTEMS)
def test_check_env_specs(system):
    check_env_specs(plant(system))


def oscillator_by_hand(s, u, tau=0.05):
    s1, s2 = s
    return [s1 + tau * s2, s2 + tau * ((1 - s1**2) * s2 - s1 + u)]


def threed_by_hand(s, u, tau=0.05):
    x, y, z = s
    return [x + tau * (y + 0.5 * z**2), y + tau * z, z + tau * u]


def threed_release_by_hand(s, u, t=0.05):
    x, y, z = s  # the release's step has no x + t y in its first equation
    return [0.5 * z * t**2 + u * t**3 / 6 + 0.5 * (z**2 * t + z * u * t**2 + u**2 * t**3 / 3), y + t * z + u * t**2 / 2,
            z + t * u]


def cartpole_by_hand(s, u, tau=0.02, m_p=0.1, m_t=1.1, g=9.8, l=1.0):
    x, xd, th, thd = s
    psi = (u + m_p * l * thd**2 * math.sin(th)) / m_t
    th_acc = (g * math.sin(th) - math.cos(th) * psi) * m_t / (l * (1.333 - m_p * math.cos(th) ** 2))
    x_acc = (psi - m_p * l * math.cos(th) * th_acc) / m_t
    return [x + tau * xd, xd + tau * x_acc, th + tau * thd, thd + tau * th_acc]

def rk4_by_hand(f, s, tau, steps=1000):
    """The flow of ds/dt = f(s) over tau: RK4 with 1,000 steps (the exact flow to ~1e-12)."""
    x, h = np.array(s, dtype=np.float64), tau / steps
    for _ in range(steps):
        k1 = f(x)
        k2 = f(x + h / 2 * k1)
        k3 = f(x + h / 2 * k2)
        k4 = f(x + h * k3)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return list(x)


def tora_by_hand(s, u, tau=1.0):
    """Benchmark9-Tora's ODE (x4' = u - 10)."""
    return rk4_by_hand(lambda x: np.array([x[1], -x[0] + 0.1 * math.sin(x[2]), x[3], u - 10.0]), s, tau)


def double_pendulum_by_hand(s, u, tau=0.02):
    """Double_Pendulum/dynamics_dp.m as the suite writes it (m = 0.5, L = 0.5, c = 0, g = 1)."""
    t1, t2 = u

    def f(x):
        th1, th2, u1, u2 = x
        c, sn = math.cos(th1 - th2), math.sin(th1 - th2)
        inner = sn * u1**2 + 8 * t2 + 2 * math.sin(th2) - c * (-(sn * u2**2) / 2 + 4 * t1 + 2 * math.sin(th1))
        return np.array([u1, u2, 4 * t1 + 2 * math.sin(th1) - (u2**2 * sn) / 2 + c * inner / (2 * (c**2 / 2 - 1)),
                         -inner / (c**2 / 2 - 1)])
    return rk4_by_hand(f, s, tau)


CASES = {
    "oscillator": (oscillator_by_hand, [[0.5, -1.2], [1.9, 1.9], [-1.0, 0.3]], [3.0, -20.0, 0.0]),
    "threed": (threed_by_hand, [[0.1, -0.2, 0.3], [0.4, 0.4, -0.45], [0.0, 0.0, 0.0]], [2.5, -10.0, 0.0]),
    "threed_release": (threed_release_by_hand, [[0.1, -0.2, 0.3], [0.4, 0.4, -0.45], [0.0, 0.0, 0.0]],
                       [2.5, -10.0, 0.0]),
    "cartpole": (cartpole_by_hand, [[0.1, -0.1, 0.05, 0.2], [-0.2, 0.15, -0.19, -0.2], [0.0] * 4], [10.0, -30.0, 0.0]),
    # continuous time: the plant's RK4 (10 substeps, float32) against the exact flow
    "tora": (tora_by_hand, [[0.65, -0.65, -0.35, 0.55], [1.0, 0.5, -1.5, 0.0], [0.0] * 4], [10.0, 12.5, 0.0], 1e-5),
    "double_pendulum": (double_pendulum_by_hand, [[1.1, 1.2, 1.0, 1.3], [-0.4, 1.4, 0.5, -1.0], [0.0] * 4],
                        [[3.0, -2.0], [-8.0, 8.0], [0.0, 0.0]], 1e-5),
}


@pytest.mark.parametrize("system", SYSTEMS)
def test_step_matches_paper_equations(system):
    by_hand, states, controls, *tolerance = CASES[system]
    n = len(states[0])
    env = plant(system, len(states), 0, f"system.disturbance=[{','.join(['0.0'] * n)}]")
    u = np.array(controls, dtype=np.float64).reshape(len(states), -1)  # a scalar control per state, or a vector
    nxt = step_from(env, states, u.tolist())
    expected = np.array([by_hand(s, u) for s, u in zip(states, controls, strict=True)])
    np.testing.assert_allclose(nxt["state"].numpy(), expected, atol=tolerance[0] if tolerance else 1e-6, rtol=0)
    np.testing.assert_allclose(nxt["u"].numpy(), u, atol=0)


def test_control_is_clipped_to_U():
    env = plant("oscillator", 2, 0, "system.disturbance=[0.0,0.0]")
    nxt = step_from(env, [[0.1, 0.1], [0.1, 0.1]], [[100.0], [-100.0]])
    assert nxt["u"][:, 0].tolist() == [20.0, -20.0]
    expected = [oscillator_by_hand([0.1, 0.1], 20.0), oscillator_by_hand([0.1, 0.1], -20.0)]
    np.testing.assert_allclose(nxt["state"].numpy(), expected, atol=1e-6)


def test_oscillator_disturbance_is_bounded_and_on_s2_only():
    env = plant("oscillator", 2000, 0)
    states = [[0.3, -0.4]] * 2000
    nxt = step_from(env, states, [[1.0]] * 2000)
    w = nxt["state"][:, 1] - torch.tensor(oscillator_by_hand([0.3, -0.4], 1.0)[1])
    assert torch.allclose(nxt["state"][:, 0], torch.tensor(0.3 + 0.05 * -0.4))
    assert w.abs().max() <= 0.05 + 1e-6
    assert w.std() > 0.02  # uniform on [-0.05, 0.05] has std 0.029


@pytest.mark.parametrize("system", SYSTEMS)
def test_seeding_reproduces(system):
    def run(seed):
        env = plant(system, 8, seed)
        policy = lambda td: td.set("action", torch.full((8, 1), 0.5))  # noqa: E731
        return env.rollout(20, policy, break_when_any_done=False)["next", "state"]

    assert torch.equal(run(3), run(3))
    assert not torch.equal(run(3), run(4))


@pytest.mark.parametrize("system", SYSTEMS)
def test_reset_samples_inside_X0(system):
    env = plant(system, 1000)
    s = env.reset()["state"]
    assert ((s >= env.init_low) & (s <= env.init_high)).all()
    assert (s.max(0).values - s.min(0).values > 0.9 * (env.init_high - env.init_low)).all()


def test_leaving_X_terminates_and_horizon_truncates():
    env = plant("threed", 2, 0)
    nxt = step_from(env, [[0.49, 0.49, 0.49], [0.0, 0.0, 0.0]], [[10.0], [0.0]])
    assert nxt["safe"][:, 0].tolist() == [False, True]
    assert nxt["terminated"][:, 0].tolist() == [True, False]
    assert nxt["reward"][0, 0] == env.reward_cfg.punishment
    traj = env.rollout(env.horizon, lambda td: td.set("action", torch.zeros(2, 1)), tensordict=env.reset(
        TensorDict({"state": torch.zeros(2, 3)}, batch_size=[2]), set_state=True), auto_reset=False)
    assert traj.shape[-1] == env.horizon
    assert traj["next", "truncated"][:, -1].all() and not traj["next", "truncated"][:, :-1].any()


def test_partial_reset_keeps_other_trajectories():
    env = plant("oscillator", 4, 0)
    start = env.reset(TensorDict({"state": torch.full((4, 2), 0.1)}, batch_size=[4]), set_state=True)
    zero = lambda td: td.set("action", torch.zeros(4, 1))  # noqa: E731
    td = env.rollout(5, zero, tensordict=start, auto_reset=False)[..., -1]["next"]
    before = td["state"].clone()
    td["_reset"] = torch.tensor([[True], [False], [True], [False]])
    out = env.reset(td)
    assert torch.equal(out["state"][[1, 3]], before[[1, 3]])
    assert not torch.equal(out["state"][[0, 2]], before[[0, 2]])
    assert out["step_count"][[0, 2]].eq(0).all() and out["step_count"][[1, 3]].eq(5).all()


@pytest.mark.parametrize("bad", [float("nan"), 1e30])
def test_blow_up_is_unsafe_and_contained(bad):
    env = plant("cartpole", 3, 0)
    nxt = step_from(env, [[0.0, 0.0, 0.0, 0.0], [0.0, bad, 0.0, bad], [0.1, 0.0, 0.0, 0.0]], [[0.0]] * 3)
    assert nxt["state"].isfinite().all()
    assert nxt["safe"][:, 0].tolist() == [True, False, True]
    assert nxt["terminated"][:, 0].tolist() == [False, True, False]


def test_wrong_initial_state_shape_is_refused():
    env = plant("oscillator", 4, 0)
    with pytest.raises(ValueError, match="shape"):
        env.reset(TensorDict({"state": torch.zeros(4, 3)}, batch_size=[4]), set_state=True)


def test_user_plant_from_own_config_dir(monkeypatch):
    example = ROOT / "docs" / "examples" / "user_plant"
    monkeypatch.syspath_prepend(str(example))
    cfg = make_cfg("system=pendulum", f"hydra.searchpath=[file://{example / 'conf'}]")
    env = ControlSystem(cfg.system, batch_size=5, reward=cfg.reward, seed=0)
    check_env_specs(env)
    nxt = step_from(env, [[0.1, 0.2]] * 5, [[1.0]] * 5)
    alpha = 9.8 * math.sin(0.1) - 0.1 * 0.2 + 1.0
    assert abs(nxt["state"][0, 0].item() - (0.1 + 0.05 * 0.2)) < 1e-6
    assert abs(nxt["state"][:, 1] - (0.2 + 0.05 * alpha)).max() <= 0.01 + 1e-6
    sys.modules.pop("my_plants", None)


def test_user_ode_plant_from_own_config_dir_simulates_and_verifies(monkeypatch, tmp_path):
    from cocktail.experts import lqr_controller
    from cocktail.nets import as_layers
    from cocktail.verify.reach import reach

    example = ROOT / "docs" / "examples" / "user_plant"
    monkeypatch.syspath_prepend(str(example))
    cfg = make_cfg("system=pendulum_ode", f"hydra.searchpath=[file://{example / 'conf'}]")
    env = ControlSystem(cfg.system, batch_size=5, reward=cfg.reward, seed=0)
    check_env_specs(env)
    assert env.rhs is not None
    lqr = lqr_controller(env, [], [])  # linearised through the RK4 step
    lo, hi = torch.tensor([0.1, 0.1], dtype=torch.float64), torch.tensor([0.12, 0.12], dtype=torch.float64)
    r = reach(as_layers(lqr), env, lo, hi, steps=20, max_splits=0, samples=1000)
    assert r.verdict == "Safe"
    sys.modules.pop("my_plants", None)


def test_an_evaluation_plant_runs_on_after_leaving_x_and_the_metrics_stop_there():
    """terminate=False: no reset mid-rollout (done only at the horizon), every step flagged, and the per-trajectory
    metrics the same as with the terminating plant, which resets the trajectory instead (disturbance-free: a
    terminating plant's partial resets draw from the generator the disturbance comes from)."""
    from cocktail.experts import LinearController
    from cocktail.metrics import as_policy
    from cocktail.rollout import simulate, trajectory_metrics

    cfg = make_cfg("system=oscillator", "system.disturbance=[0.0,0.0]")
    states = torch.tensor([[0.1, 0.1], [1.9, 1.9], [-1.9, 1.9]])  # the last two leave X within a few steps
    controller = LinearController(torch.tensor([[0.0, -5.0]]))  # pushes s2 outward: fails from the edge
    runs = {}
    for terminate in (True, False):
        env = ControlSystem(cfg.system, batch_size=3, reward=cfg.reward, seed=0, terminate=terminate)
        runs[terminate] = simulate(env, as_policy(controller), states)
    flat = runs[False]
    assert not flat["next", "done"][:, :-1].any() and flat["next", "done"][:, -1].all()
    assert not flat["next", "terminated"].any()
    assert (~flat["next", "safe"][1:, :, 0]).any(-1).all()  # both edge states leave X and run on
    a, b = trajectory_metrics(runs[True]), trajectory_metrics(runs[False])
    assert torch.equal(a["safe"], b["safe"]) and not a["safe"][1:].any()
    torch.testing.assert_close(a["energy"], b["energy"])
    torch.testing.assert_close(a["return"], b["return"])


def test_noise_blocks_must_divide_the_batch():
    cfg = make_cfg("system=oscillator")
    with pytest.raises(ValueError, match="noise_blocks=3 must be >= 1 and divide the batch size 4"):
        ControlSystem(cfg.system, batch_size=4, noise_blocks=3)


@pytest.mark.parametrize("override, message", [
    ("system.dynamics=my_plants.nowhere.step", r"system\.dynamics: cannot import 'my_plants\.nowhere\.step': "
                                               r"ModuleNotFoundError: No module named 'my_plants'"),
    ("system.dynamics=cocktail.systems.oscillator.dynamix", r"cannot import 'cocktail\.systems\.oscillator\.dynamix'"),
    ("system.dynamics=conftest.vdp_rhs", r"conftest\.vdp_rhs\(state \[2, 2\], u \[2, 1\], tau, \*\*system\.params\) "
                                         r"raised TypeError: vdp_rhs\(\) takes 2 positional arguments but 3"),
    ("+system.params.k=1.0", r"unexpected keyword argument 'k' \(system\.params: \['k'\]\)"),
    ("system.dynamics=conftest.three_states", r"must return a tensor of shape \[2, 2\] \(next states\), got \(2, 3\)"),
])
def test_a_user_plant_mistake_is_named_in_one_line(override, message):
    from cocktail.config import ConfigError
    from cocktail.validate import validate

    with pytest.raises(ConfigError, match=message) as raised:
        validate(make_cfg("system=oscillator", override))
    assert "\n" not in str(raised.value)


def test_a_plant_written_with_tensor_methods_is_enclosed_and_verified(tmp_path):
    from conftest import job, random_net

    from cocktail.affine import Affine, NotEnclosable
    from cocktail.verify.run import verify_layers

    cfg = make_cfg("system=oscillator", "system.dynamics=conftest.method_oscillator", "verifier=reach",
                   "verifier.reach.steps=5", "verifier.reach.samples=200")
    env = ControlSystem(cfg.system, batch_size=1)
    g = torch.Generator().manual_seed(0)
    lo = -2 + 3.5 * torch.rand(32, 2, generator=g, dtype=torch.float64)  # boxes across 0, where |.| and clamp kink
    hi = lo + 0.5
    u = Affine(torch.full((32, 1), 1.0, dtype=torch.float64), torch.zeros(32, 1, 2, dtype=torch.float64),
               torch.full((32, 1), 0.5, dtype=torch.float64))
    b_lo, b_hi = env.dynamics(Affine.from_box(lo, hi), u, env.tau).box()
    x = lo.unsqueeze(1) + (hi - lo).unsqueeze(1) * torch.rand(32, 3000, 2, generator=g, dtype=torch.float64)
    y = env.dynamics(x, 0.5 + torch.rand(32, 3000, 1, generator=g, dtype=torch.float64), env.tau)
    assert (y >= b_lo.unsqueeze(1) - 1e-12).all() and (y <= b_hi.unsqueeze(1) + 1e-12).all()
    out = verify_layers(random_net(0, 2, 8, 1, "relu"), env, cfg.verifier, job(cfg, env, tmp_path))
    assert out["reach"]["verdict"] in ("Safe", "Unsafe", "Unknown")  # decided, not refused
    with pytest.raises(NotEnclosable, match="exp is not supported"):  # a method with no enclosure: its reason
        Affine.from_box(lo, hi).exp()


def test_a_plant_that_returns_nan_inside_X_is_named():
    from cocktail.config import ConfigError
    from cocktail.verify.sets import inside_X
    from cocktail.verify.simulate import sample_trajectories

    cfg = make_cfg("system=oscillator", "system.dynamics=conftest.nan_oscillator")
    env = ControlSystem(cfg.system, batch_size=2)
    with pytest.raises(ConfigError, match=r"returned \[nan, nan\] from state \[1.6.*control \[0.0\] at step 0"):
        step_from(env, [[0.0, 0.0], [1.6, 0.0]], [[0.0], [0.0]])
    with pytest.raises(ConfigError, match=r"returned \[nan, nan\] from state \[1.[5-9]"):  # the verifier's samples
        sample_trajectories([torch.nn.Linear(2, 1).double()], env, torch.tensor([1.0, -0.5]), torch.tensor([1.9, 0.5]),
                            3, 100)
    assert not inside_X(env, torch.tensor([[0.0, -torch.inf]]), torch.tensor([[0.1, 0.1]])).any()
