"""Artefact files: written atomically with the mode the user's umask gives, and broken ones named in one line."""

import pytest

from cocktail.io import UMASK, ArtefactError, load_torch, save_json, save_torch


def test_artefacts_get_the_mode_of_the_umask_not_0600(tmp_path):
    path = save_json({"a": 1}, tmp_path / "results.json")
    assert path.stat().st_mode & 0o777 == 0o666 & ~UMASK  # 0644 under the usual umask: collaborators can read it


def test_a_corrupt_checkpoint_is_one_line_that_names_the_file_and_the_fix(tmp_path):
    path = save_torch({"kind": "x"}, tmp_path / "k.pt")
    path.write_bytes(path.read_bytes()[:20])
    with pytest.raises(ArtefactError) as err:
        load_torch(path)
    message = str(err.value)
    assert "\n" not in message and str(path) in message and "re-run" in message
    assert save_json([], tmp_path / "ok.json").is_file()
