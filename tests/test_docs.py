"""The Examples in the public classes' docstrings run and say what they show."""

import doctest
import importlib

import pytest

MODULES = ["cocktail.registry", "cocktail.checkpoint", "cocktail.keys", "cocktail.verify.lipschitz", "cocktail.methods",
           "cocktail.metrics", "cocktail.mixing", "cocktail.systems.base", "cocktail.verify.polar"]


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples(name):
    result = doctest.testmod(importlib.import_module(name))
    assert result.attempted > 0 and result.failed == 0, result
