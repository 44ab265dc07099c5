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

import sys as _sys

if _sys.argv[:1] == ["-m"] and "can" not in _sys.modules:
    # run as a program (python -m ecu, ecu.store; this package is imported while sys.argv[0] is
    # still "-m"): python-can imports asammdf, where the mf4 extra installed it, as soon as `can`
    # loads (can.io.mf4), and this process reads a bus and writes no log.  That was ~90 MB of the
    # ECU's peak RSS (the imports alone 134 -> 44 MB; the live ECU's VmHWM 151 MB against its
    # 150 MB budget) and ~0.3 s of its start.  Marked absent, python-can's MF4 support is off in
    # this process only: plant --log x.mf4 and tools.analyze (other processes) keep it.
    _sys.modules.setdefault("asammdf", None)

from .analysis import AnalysisConfig
from .arrays import analyse_arrays
from .model import DrivetrainModel, ModelError, load_model, model_from_dict
from .pipeline import EcuPipeline, StartAborted, StartBegun, StartReport
from .sample import Sample

__all__ = [
    "analyse_arrays", "EcuPipeline", "Sample", "StartReport", "StartBegun", "StartAborted",
    "DrivetrainModel", "ModelError", "load_model", "model_from_dict", "AnalysisConfig",
]
