"""Plants. A plant is a dynamics function plus a YAML in ``conf/system/``.

:class:`PlantModel` is a plant's mathematics; :class:`Plant` carries it alone (verification), ``ControlSystem`` as a
TorchRL env (training, evaluation). ``ControlSystem`` and ``make_plant`` are imported on first use: TorchRL's import
is most of ``python -m cocktail.verify``'s start, and verification needs no env.
"""

from cocktail.systems.box import Interval, clip_box, sample_box
from cocktail.systems.checks import check_plant_function, validate_system
from cocktail.systems.plant import Plant, PlantModel, evaluation_states, make_model, validation_states

__all__ = ["ControlSystem", "Interval", "Plant", "PlantModel", "check_plant_function", "clip_box", "evaluation_states",
           "make_model", "make_plant", "sample_box", "validate_system", "validation_states"]


def __getattr__(name: str):
    if name in ("ControlSystem", "make_plant"):
        from cocktail.systems import base

        return getattr(base, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
