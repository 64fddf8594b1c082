"""Plants. A plant is a dynamics function plus a YAML in ``conf/system/``."""

from cocktail.systems.base import ControlSystem, clip_box, make_plant, sample_box
from cocktail.systems.checks import check_plant_function, validate_system

__all__ = ["ControlSystem", "check_plant_function", "clip_box", "make_plant", "sample_box", "validate_system"]
