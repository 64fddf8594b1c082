"""No file a user is handed runs code unless the user says so: each loader meets a file that runs a payload when
unpickled (it creates a marker file), and one process per run dir."""

import base64
import json
import os
import pickle
import signal
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import pytest
import torch

from cocktail.checkpoint import load_buffer
from cocktail.experts.imported import sb3_expert, torchrl_expert
from cocktail.io import ArtefactError, exclusive, load_torch
from cocktail.nets import MLPController

ROOT = Path(__file__).resolve().parents[1]
SB3_ZIP = ROOT / "cocktail" / "zoo" / "gym_pendulum" / "sb3_sac.zip"


class Payload:
    """Unpickled, it creates ``marker``."""

    def __init__(self, marker: Path):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def sb3_zip_with(path: Path, edit) -> Path:
    """The shipped SB3 zip with its ``data`` JSON changed by ``edit``."""
    with zipfile.ZipFile(SB3_ZIP) as src, zipfile.ZipFile(path, "w") as dst:
        for item in src.infolist():
            body = src.read(item)
            if item.filename == "data":
                data = json.loads(body)
                edit(data)
                body = json.dumps(data).encode()
            dst.writestr(item, body)
    return path


def serialized(obj) -> str:
    return base64.b64encode(pickle.dumps(obj)).decode()


def test_an_sb3_zip_is_read_without_running_its_pickles(tmp_path):
    marker = tmp_path / "MARKER"
    path = sb3_zip_with(tmp_path / "payload.zip",
                        lambda d: d["observation_space"].update({":serialized:": serialized(Payload(marker))}))
    expert = sb3_expert(path, 3, 1)  # the plain fields suffice: the payload is never decoded
    reference = sb3_expert(SB3_ZIP, 3, 1, trusted=True)
    x = torch.randn(8, 3)
    torch.testing.assert_close(expert(x), reference(x))
    assert not marker.exists()
    with pytest.raises(ArtefactError):  # trusted: SB3 unpickles it, and the payload runs (this test's proof it is one)
        sb3_expert(path, 3, 1, trusted=True)
    assert marker.exists()


def test_an_sb3_zip_that_needs_unpickling_is_refused_naming_trusted(tmp_path):
    marker = tmp_path / "MARKER"
    kwargs = {":type:": "<class 'dict'>", ":serialized:": serialized(Payload(marker)),
              "features_extractor_class": "<class 'mine.Extractor'>"}
    path = sb3_zip_with(tmp_path / "kwargs.zip", lambda d: d.update(policy_kwargs=kwargs))
    with pytest.raises(ArtefactError, match="policy_kwargs.*trusted=true"):
        sb3_expert(path, 3, 1)
    foreign = sb3_zip_with(tmp_path / "class.zip", lambda d: d["policy_class"].update(__module__="mine.policies"))
    with pytest.raises(ArtefactError, match="policy_class.*mine.policies.*trusted=true"):
        sb3_expert(foreign, 3, 1)
    assert not marker.exists()


def test_an_sb3_activation_is_read_from_its_plain_name(tmp_path):
    kwargs = {":type:": "<class 'dict'>", ":serialized:": "not decoded", "net_arch": [64, 64], "use_sde": False,
              "activation_fn": "<class 'torch.nn.modules.activation.ReLU'>"}
    path = sb3_zip_with(tmp_path / "relu.zip", lambda d: d.update(policy_kwargs=kwargs))
    expert = sb3_expert(path, 3, 1)
    assert isinstance(expert.policy.actor.latent_pi[1], torch.nn.ReLU)


def test_checkpoints_buffers_and_actors_refuse_a_payload(tmp_path):
    marker = tmp_path / "MARKER"
    path = tmp_path / "payload.pt"
    torch.save({"kind": "replay_buffer", "state": Payload(marker)}, path)
    with pytest.raises(ArtefactError, match="payload.pt"):
        load_buffer(path, 16)
    with pytest.raises(ArtefactError, match="payload.pt"):
        load_torch(path)
    with pytest.raises(ArtefactError, match="payload.pt"):
        MLPController.load(path)
    with pytest.raises(ArtefactError, match="trusted=true"):
        torchrl_expert(path)
    assert not marker.exists()


HOLD = "import sys, time; from cocktail.io import exclusive\nwith exclusive(sys.argv[1]):\n    print('held', flush=True)\n    time.sleep(60)\n"


def test_one_process_per_run_dir_and_a_killed_holder_frees_it(tmp_path):
    holder = subprocess.Popen([sys.executable, "-c", HOLD, str(tmp_path)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(ArtefactError, match=f"in use by process {holder.pid}"):
            with exclusive(tmp_path):
                pass
    finally:
        os.kill(holder.pid, signal.SIGKILL)
        holder.wait()
    with exclusive(tmp_path):  # released by the OS: nothing stale to remove
        assert (tmp_path / ".lock").read_text().strip() == str(os.getpid())


def test_a_second_run_on_a_held_dir_writes_nothing(tmp_path):
    from conftest import make_cfg

    from cocktail.schedule import run

    holder = subprocess.Popen([sys.executable, "-c", HOLD, str(tmp_path)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        start = time.monotonic()
        with pytest.raises(ArtefactError, match=f"process {holder.pid}"):
            run(make_cfg("system=oscillator", "stage=plant"), tmp_path)
        assert time.monotonic() - start < 30
        assert sorted(p.name for p in tmp_path.iterdir()) == [".lock"]
    finally:
        os.kill(holder.pid, signal.SIGKILL)
        holder.wait()
