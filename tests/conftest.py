from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from torch import nn

from cocktail.config import register
from cocktail.metrics import Scorer
from cocktail.nets import as_layers
from cocktail.systems import evaluation_states, make_plant

ROOT = Path(__file__).resolve().parents[1]
CONF = ROOT / "conf"
# every torch plant shipped in conf/system/ (differentiable, verifiable), and every Gymnasium one (tests/test_gym.py)
_PLANTS = {p.stem: "\ngym:" in "\n" + p.read_text() for p in (CONF / "system").glob("*.yaml")}
SYSTEMS = sorted(name for name, gym in _PLANTS.items() if not gym)
GYM_SYSTEMS = sorted(name for name, gym in _PLANTS.items() if gym)

register()


def make_cfg(*overrides: str, config_dir: Path = CONF):
    """Compose the project config exactly as ``python -m cocktail.main`` would."""
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(config_dir), version_base="1.3"):
        return compose(config_name="config", overrides=list(overrides))


def eval_scorer(cfg) -> Scorer:
    """Metrics on the config's evaluation set, as the evaluate stage computes them."""
    return Scorer(cfg.system, cfg.reward, evaluation_states(make_plant(cfg.system), cfg.eval), seed=0)


@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)


def numpy_oscillator(s, u, tau):
    """The oscillator's step computed outside torch: a user plant that gives no gradients."""
    import numpy as np

    x = s.detach().numpy()
    a = u.detach().numpy()[..., 0]
    out = np.stack([x[..., 0] + tau * x[..., 1], x[..., 1] + tau * ((1 - x[..., 0] ** 2) * x[..., 1] - x[..., 0] + a)],
                   -1)
    return torch.from_numpy(out).to(s.dtype)


def log1p_oscillator(s, u, tau):
    """An oscillator-like step using torch.log1p, which affine arithmetic cannot enclose."""
    s1, s2 = s.unbind(-1)
    return torch.stack((s1 + tau * s2, s2 + tau * (torch.log1p(s1 * s1) - s1 + u[..., 0])), dim=-1)


def singular_oscillator(s, u, tau):
    """A step whose Jacobian at the origin is infinite (sqrt of |s1|): LQR cannot linearise it."""
    s1, s2 = s.unbind(-1)
    return torch.stack((s1 + tau * s2, s2 + tau * (s1.abs().sqrt() + u[..., 0])), dim=-1)


def double_integrator(s, u, tau):
    """A linear plant (position, velocity; the exact step under a constant force, so the force moves both): its
    attacked reachable sets have a closed form to compare with."""
    s1, s2 = s.unbind(-1)
    return torch.stack((s1 + tau * s2 + tau**2 / 2 * u[..., 0], s2 + tau * u[..., 0]), dim=-1)


def vdp_rhs(s, u):
    """The Van der Pol oscillator in continuous time (the shipped oscillator is its Euler step)."""
    s1, s2 = s.unbind(-1)
    return torch.stack((s2, (1 - s1**2) * s2 - s1 + u[..., 0]), dim=-1)


ACTS = {"relu": nn.ReLU, "tanh": nn.Tanh, "sigmoid": nn.Sigmoid}


def random_net(seed, n_in, width, depth, act, n_out=1):
    torch.manual_seed(seed)
    layers, d = [], n_in
    for _ in range(depth):
        layers += [nn.Linear(d, width), ACTS[act]()]
        d = width
    layers.append(nn.Linear(d, n_out))
    return as_layers(nn.Sequential(*layers))


def job(cfg, plant, out_dir):
    """A verifier's job for a test: named "k", writing to ``out_dir``, the run's seed and evaluation states."""
    from cocktail.verify.run import Job

    return Job("k", out_dir, int(cfg.seed), evaluation_states(plant, cfg.eval))


def dies_on_arrival():
    """Raises where it is called: unpickled in a spawned child, before the child's own code (and logging) runs."""
    raise ValueError("cannot find context for 'loky'")


class FailsToUnpickle:
    """An argument whose unpickling, in the child, raises as a launcher worker's start method does."""

    def __reduce__(self):
        return dies_on_arrival, ()


def three_states(s, u, tau):
    """A step that returns three states for a two-state plant."""
    return torch.cat([s, u], -1)


def holds_a_semaphore_and_waits(started):
    """A side lane's target that holds a semaphore (as tqdm's lock does), says so in the file ``started``, and would
    run for a minute."""
    import multiprocessing
    import time

    lock = multiprocessing.get_context("spawn").Lock()
    with lock:
        started.touch()
        time.sleep(60)


def pytest_collection_modifyitems(items):
    """The end-to-end runs first: with ``-n 2`` the short tests then fill the gaps beside them instead of leaving
    one worker alone with the last long run."""
    items.sort(key=lambda item: item.get_closest_marker("slow") is None)


def method_oscillator(s, u, tau):
    """The oscillator with a damping written in tensor methods (``.abs()``, ``.clamp()``, ``.sin()``, ``** 2``)."""
    s1, s2 = s.unbind(-1)
    damping = (1 - s1**2) * s2 - 0.1 * s2.abs() * s2.clamp(-1.0, 1.0) + 0.05 * s1.sin()
    return torch.stack((s1 + tau * s2, s2 + tau * (damping - s1 + u[..., 0])), dim=-1)


def nan_oscillator(s, u, tau):
    """The oscillator, but NaN wherever s1 > 1.5 (inside X): a user plant's bug."""
    s1, s2 = s.unbind(-1)
    nxt = torch.stack((s1 + tau * s2, s2 + tau * ((1 - s1**2) * s2 - s1 + u[..., 0])), dim=-1)
    return torch.where((s1 > 1.5).unsqueeze(-1), torch.nan, nxt)
