"""Plants. A plant is a dynamics function plus a YAML in ``conf/system/``."""

from cocktail.systems.base import ControlSystem, sample_box

__all__ = ["ControlSystem", "sample_box"]
