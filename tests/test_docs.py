"""The Examples in the public classes' docstrings run and say what they show."""

import doctest
import importlib

import pytest
from conftest import ROOT

MODULES = ["cocktail.registry", "cocktail.checkpoint", "cocktail.reads", "cocktail.keys", "cocktail.verify.lipschitz", "cocktail.methods",
           "cocktail.metrics", "cocktail.mixing", "cocktail.systems.base", "cocktail.verify.polar"]


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples(name):
    result = doctest.testmod(importlib.import_module(name))
    assert result.attempted > 0 and result.failed == 0, result


def test_the_plant_configs_shown_in_user_plant_md_are_the_shipped_ones():
    """A user copies the doc's YAML literally: every system config it shows is a shipped file, complete."""
    import re

    import yaml

    doc = (ROOT / "docs" / "user_plant.md").read_text()
    shown = [yaml.safe_load(b) for b in re.findall(r"```yaml\n(.*?)```", doc, re.S) if re.search(r"^name: ", b, re.M)]
    shipped = ROOT / "docs" / "examples" / "user_plant" / "conf" / "system"
    assert len(shown) == 2 and all(s == yaml.safe_load((shipped / f"{s['name']}.yaml").read_text()) for s in shown)
