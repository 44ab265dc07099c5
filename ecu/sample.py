"""The estimator's input sample: what ecu.frames makes of a pair of input frames and what
ecu.pipeline consumes.  Pure data (no I/O), so the numeric core does not import the I/O edge."""
from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Sample:
    t: float                  # s, frame timestamp (later of the pair)
    dt: float                 # s, interval since the previous sample (n × cycle)
    engine_speed: float       # rad/s, mean over the interval
    isg_speed: float          # rad/s
    isg_torque: float         # N·m, mean applied over the interval
    fuel_injection: bool | None
    seq: int                  # ISG sequence number
    resync: bool = False      # first sample after a (re)start: dt is one cycle by convention
    cycle: float = 0.0        # s, the input cycle the sequence step stands for

    def __init__(self, t: float, dt: float, engine_speed: float, isg_speed: float, isg_torque: float,
                 fuel_injection: bool | None, seq: int, resync: bool = False, cycle: float = 0.0):
        # the fields at once (a frozen dataclass's own __init__ sets them one object.__setattr__
        # at a time: 2.3 against 0.7 us, and the decoder makes one per input cycle)
        self.__dict__.update(t=t, dt=dt, engine_speed=engine_speed, isg_speed=isg_speed, isg_torque=isg_torque,
                             fuel_injection=fuel_injection, seq=seq, resync=resync, cycle=cycle)
