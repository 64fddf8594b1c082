"""Plants. A plant is a dynamics function plus a YAML in ``conf/system/``."""

from cocktail.systems.base import ControlSystem, clip_box, make_plant, sample_box, validate_system

__all__ = ["ControlSystem", "clip_box", "make_plant", "sample_box", "validate_system"]
