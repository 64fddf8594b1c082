from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra

from cocktail.config import register

ROOT = Path(__file__).resolve().parents[1]
CONF = ROOT / "conf"
SYSTEMS = ["oscillator", "threed", "cartpole"]

register()


def make_cfg(*overrides: str, config_dir: Path = CONF):
    """Compose the project config exactly as ``python -m cocktail.main`` would."""
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(config_dir), version_base="1.3"):
        return compose(config_name="config", overrides=list(overrides))


@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)
