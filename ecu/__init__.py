"""The ECU: a pure numeric core (samples → ESKF → start detection → CWT → learning) behind thin
I/O edges (``frames``, ``service``, ``store``, ``python -m ecu``).

From Python::

    import ecu
    reports = ecu.analyse_arrays(t, engine_speed, motor_speed, motor_torque)   # rad/s, N·m, s
    reports[0].to_dict()["natural_frequency_hz"]

``EcuPipeline.feed(Sample)`` is the one estimator both the ECU's tick loop and the offline tools
call.  This package's namespace holds the numeric core only (no bus, no files).
"""
from __future__ import annotations

from .analysis import AnalysisConfig
from .arrays import analyse_arrays
from .model import DrivetrainModel, ModelError, load_model, model_from_dict
from .pipeline import EcuPipeline, StartAborted, StartBegun, StartReport
from .sample import Sample

__all__ = [
    "analyse_arrays", "EcuPipeline", "Sample", "StartReport", "StartBegun", "StartAborted",
    "DrivetrainModel", "ModelError", "load_model", "model_from_dict", "AnalysisConfig",
]
