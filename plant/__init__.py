"""The drivetrain plant: 6-DOF physics (``params``, ``model``, ``integrator``, ``simulate``, pure)
and its CAN front (``can_front``, ``python -m plant``).

From Python::

    import plant
    plant.describe()["drivetrain_mode"]            # f_n and ζ of the default drivetrain
    from plant.simulate import simulate            # the start-up simulation, one Sample per cycle
    samples = list(simulate(plant.PlantParams(), starts=2))
"""
from __future__ import annotations

from .params import ParamsError, PlantParams, load_params, params_from_dict
from .simulate import Disturbances, Sample
from .summary import describe

__all__ = ["describe", "PlantParams", "ParamsError", "load_params", "params_from_dict", "Disturbances",
           "Sample"]
