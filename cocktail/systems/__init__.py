"""Plants. A plant is a dynamics function plus a YAML in ``conf/system/``."""

from cocktail.systems.base import ControlSystem, make_plant
from cocktail.systems.box import Interval, clip_box, sample_box
from cocktail.systems.checks import check_plant_function, validate_system

__all__ = ["ControlSystem", "Interval", "check_plant_function", "clip_box", "make_plant", "sample_box", "validate_system"]
