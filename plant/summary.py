"""What the plant is: its modal analysis and parameters as one JSON-ready dict (``python -m
plant --describe``, ``plant.describe()``).  Pure, no I/O but reading a parameter file."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from . import model
from .params import PlantParams, load_params, params_from_dict


def plain(obj):
    """JSON-ready copy: numpy scalars/arrays → plain floats/lists."""
    if isinstance(obj, dict):
        return {str(k): plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple, np.ndarray)):
        return [plain(v) for v in obj]
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        return float(obj)
    return obj


def describe(params: PlantParams | dict | str | Path | None = None) -> dict:
    """The plant's natural frequencies (damper stages 1 and 2), 2nd-order critical speed,
    drivetrain mode (f_n, ζ), its eq.-6 reduction (keq, gear_ratio, inertia_isg, inertia_ice: the
    truth the ECU's learning is compared with) and all parameters.  ``params``: None (the
    defaults), a PlantParams, a dict (as a JSON parameter file) or a JSON/TOML path;
    plant.params.ParamsError when it is not valid."""
    if params is None:
        params = PlantParams()
    elif isinstance(params, dict):
        params = params_from_dict(params)
    elif not isinstance(params, PlantParams):
        params = load_params(params)
    return plain({**model.describe(params.drivetrain), "params": params.to_dict()})
