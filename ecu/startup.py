"""Start-up detection: WaitingForStart → StartInProgress → (Analysing → Reported) state machine.

Pure logic on samples (engine speed rpm, ISG torque N·m, fuel injection flag or None):
* armed once the engine has been at rest (|n| < `rest_speed_rpm`) for `rest_hold_s`;
* a start begins when, armed, the ISG pushes (|T_ISG| > `crank_torque_nm`) and the engine turns
  (n > `crank_speed_rpm`); the window opens `pre_trigger_s` earlier (the samples before the
  trigger are kept by the pipeline);
* it is fired at the first sample with fuel injection on (or, for logs without that signal, at
  n ≥ `fired_fraction`·`idle_speed_rpm`);
* it ends `settle_s` after firing (the ISG has backed off and the speed settled), provided the
  engine ran up to `min_run_up_fraction` of the idle speed;
* it is aborted — no result — on a stall (n back below `stall_speed_rpm` after cranking), a
  window longer than `max_window_s`, or an input timeout (reported by the caller).
"""
from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class StartConfig:
    rest_speed_rpm: float = 80.0      # an engine that stopped still rocks in its compression wells (±20-40 rpm)
    rest_hold_s: float = 0.1
    crank_torque_nm: float = 5.0
    crank_speed_rpm: float = 10.0
    stall_speed_rpm: float = 60.0
    idle_speed_rpm: float = 1450.0
    fired_fraction: float = 0.9
    settle_s: float = 0.6
    pre_trigger_s: float = 0.05
    min_crank_s: float = 0.15
    max_window_s: float = 3.0
    min_run_up_fraction: float = 0.6    # a start must reach 60 % of the idle speed


class StartDetector:
    """`update(t, engine_rpm, isg_torque_nm, fuel)` → None | 'begin' | 'end' | ('abort', reason)."""

    def __init__(self, config: StartConfig = StartConfig()):
        self.config = config
        self.reset()

    def reset(self) -> None:
        self.phase = "unarmed"        # unarmed | armed | cranking | fired
        self.rest_since = None
        self.t_begin = None
        self.t_fired = None
        self.peak_rpm = 0.0

    def update(self, t: float, engine_rpm: float, isg_torque_nm: float, fuel: bool | None):
        c = self.config
        if self.phase in ("unarmed", "armed"):
            at_rest = abs(engine_rpm) < c.rest_speed_rpm
            if self.phase == "unarmed":
                if at_rest:
                    self.rest_since = t if self.rest_since is None else self.rest_since
                    if t - self.rest_since >= c.rest_hold_s:
                        self.phase = "armed"
                else:
                    self.rest_since = None
                return None
            if abs(isg_torque_nm) > c.crank_torque_nm and engine_rpm > c.crank_speed_rpm:
                self.phase = "cranking"
                self.t_begin = t
                self.t_fired = None
                self.peak_rpm = engine_rpm
                return "begin"
            if not at_rest:
                self.phase, self.rest_since = "unarmed", None
            return None
        self.peak_rpm = max(self.peak_rpm, engine_rpm)
        if t - self.t_begin > c.max_window_s:
            return self._abort("start did not complete within %.1f s" % c.max_window_s)
        if self.peak_rpm > 3 * c.stall_speed_rpm and engine_rpm < c.stall_speed_rpm:
            return self._abort("engine stalled at %.0f rpm" % engine_rpm)
        if self.phase == "cranking":
            fired = fuel if fuel is not None else engine_rpm >= c.fired_fraction * c.idle_speed_rpm
            if fired:
                if t - self.t_begin < c.min_crank_s:
                    return self._abort("start too short (fired %.2f s after cranking began)" % (t - self.t_begin))
                self.phase, self.t_fired = "fired", t
            return None
        if fuel is False:
            return self._abort("fuel injection stopped during the start")
        if t - self.t_fired >= c.settle_s:
            if self.peak_rpm < c.min_run_up_fraction * c.idle_speed_rpm:
                return self._abort("engine did not run up (peak %.0f rpm, idle %.0f rpm)"
                                   % (self.peak_rpm, c.idle_speed_rpm))
            self.phase, self.rest_since = "unarmed", None
            return "end"
        return None

    def _abort(self, reason: str):
        self.phase, self.rest_since = "unarmed", None
        return ("abort", reason)

    def abort(self, reason: str):
        """Abort from outside (input timeout); returns the abort event or None if no start runs."""
        if self.phase in ("cranking", "fired"):
            return self._abort(reason)
        self.phase, self.rest_since = "unarmed", None
        return None

    @property
    def in_progress(self) -> bool:
        return self.phase in ("cranking", "fired")
