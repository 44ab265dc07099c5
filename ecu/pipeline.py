"""The estimator pipeline: samples → ESKF → start detection → window → analysis → learning.

One implementation, two front ends: the ECU's tick loop (ecu.service) and the batch path
(tools.analyze) both call `EcuPipeline.feed(sample)` in sample order and get the same events.
No I/O, no clocks: time is the samples' own.
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field, replace

import numpy as np

from dbc import EcuState, FaultFlag

from .analysis import AnalysisConfig, StartAnalysis, Window, analyse
from .identify import identify, reestimate, with_learned
from .eskf import Eskf, EskfTuning
from .model import DrivetrainModel
from .plausibility import Plausibility, confirmed_level, gear_ratio_reason, jump_reason
from .sample import Sample
from .startup import StartConfig, StartDetector

RPM_PER_RAD_S = 60.0 / (2.0 * math.pi)
FILLED_ENGINE, FILLED_ISG = 1, 2        # window rows: which channel's frame was lost


@dataclass(frozen=True)
class StartBegun:
    start_id: int
    t: float


@dataclass(frozen=True)
class StartAborted:
    start_id: int
    t: float
    reason: str


@dataclass(frozen=True)
class StartReport:
    start_id: int
    t_start: float
    t_end: float
    analysis: StartAnalysis
    model_before: DrivetrainModel
    model_after: DrivetrainModel
    samples: int
    window: Window | None = field(default=None, repr=False, compare=False)   # the analysed samples
    # the model the start's estimate ran on: "nominal" (configured), "identified" (from this or an
    # earlier start's log alone, ecu.identify), "learned" (an earlier start's accepted set)
    model_source: str = "nominal"
    assumptions: tuple = ()

    def to_dict(self) -> dict:
        """The `tools.analyze --json` start schema."""
        a, res, lr = self.analysis, self.analysis.resonance, self.analysis.learning
        nan2none = lambda v: None if v is None or (isinstance(v, float) and not math.isfinite(v)) else float(v)
        return {
            "start_id": self.start_id, "t_start": self.t_start, "t_end": self.t_end,
            "resonance_frequency_hz": nan2none(res.frequency_hz),
            "resonance_amplitude_nm": nan2none(res.amplitude),
            "band_hz": [nan2none(res.band_hz[0]), nan2none(res.band_hz[1])],
            "paper_frequency_hz": nan2none(res.paper_frequency_hz),
            "paper_band_hz": [nan2none(res.paper_band_hz[0]), nan2none(res.paper_band_hz[1])],
            "natural_frequency_hz": nan2none(a.natural_frequency_hz),
            "damping_ratio": nan2none(a.damping_ratio),
            "keq": nan2none(lr.keq), "gear_ratio": nan2none(lr.gear_ratio),
            "inertia_isg": nan2none(lr.inertia_isg), "inertia_ice": nan2none(lr.inertia_ice),
            "std_errors": {k: nan2none(v) for k, v in lr.std_errors.items()},
            "params_accepted": lr.accepted,
            "reasons": list(a.reasons),
            "samples": self.samples,
            "analysis_ms": 1e3 * a.analysis_time_s,
            "model_source": self.model_source,
            "assumptions": list(self.assumptions),
        }


@dataclass
class EcuPipeline:
    model: DrivetrainModel = field(default_factory=DrivetrainModel)
    tuning: EskfTuning = field(default_factory=EskfTuning)
    start_config: StartConfig = field(default_factory=StartConfig)
    analysis_config: AnalysisConfig = field(default_factory=AnalysisConfig)
    learn: bool = True              # switch the ESKF to accepted learned parameters
    # blind: no nominal model; the first start identifies one from its own samples (ecu.identify)
    identify: bool = False
    cycle_s: float | None = None    # input cycle (DBC); None: the first sample's interval
    # True: a finished start's analysis waits for complete_analysis() (the ECU's tick runs it
    # after its cyclic sends); False: feed() runs it and returns the report at once
    defer_analysis: bool = False
    # the last reports kept in `reports` (a ring): the live ECU sends each start's results and
    # stores its learned values, then needs the report no more; each holds its window (~12 KB:
    # kept for ever, +11.8 KB per start).  None keeps every report (offline analysis of a log).
    keep_reports: int | None = 16
    # learned sets beyond physics are quarantined (ecu.plausibility): i against the design value
    # (the nominal model's; None: this model's, none in blind mode), start-to-start jumps
    plausibility: Plausibility = field(default_factory=Plausibility)
    nominal_gear_ratio: float | None = None

    def __post_init__(self):
        self.eskf = Eskf(self.model, self.tuning)
        self.detector = StartDetector(self.start_config)
        self.state = EcuState.WAITING_FOR_START
        self.faults = FaultFlag.NONE
        self.start_id = 0
        if self.keep_reports is not None and self.keep_reports < 1:
            raise ValueError("keep_reports must be None or >= 1")
        self.reports: deque[StartReport] = deque(maxlen=self.keep_reports)
        self._initialised = False
        self._clock = 0.0
        self._t_origin = None                  # the first sample's t: the detector's clock counts from it
        self._flank = 0.0
        self._history = deque(maxlen=256)       # recent samples, for the pre-trigger part
        self._window = None
        self._t_begin = None
        self.last_t = None
        self._fuel = None                       # the last FuelInjection seen (None: not sent)
        self._finished = None                   # (rows, t_end, cycle) of a start awaiting analysis
        # what the ESKF's model is: blind (a placeholder until a start identifies one), nominal,
        # identified or learned (StartReport.model_source)
        self.model_source = "blind" if self.identify else "nominal"
        self.assumptions: tuple = ()
        if self.nominal_gear_ratio is None and not self.identify:
            self.nominal_gear_ratio = self.model.gear_ratio
        self.learned_history: list[dict] = []   # accepted learned sets, oldest first
        self.jumped: list[dict] = []            # consecutive sets quarantined as jumps
        self._taint = None          # why the start in progress must not be learned (input conflict)

    def seed_history(self, sets) -> None:
        """Earlier accepted learned sets (a store's history, oldest first) for the jump check."""
        self.learned_history = [dict(s) for s in sets][-self.plausibility.history:]

    def taint(self, reason: str) -> None:
        """The inputs of the start in progress (or awaiting analysis) are not to be trusted
        (two senders on one ID, a flood): its report says why, nothing is learned from it."""
        if (self.detector.in_progress or self._finished is not None) and self._taint is None:
            self._taint = reason

    # ------------------------------------------------------------------------------------
    def set_input_cycle(self, cycle_s: float) -> None:
        """The input cycle (s) the samples come at: the ESKF's discretisation is prepared for it
        now (scipy's expm off the first sample's path).  A sample whose own cycle differs
        switches it again."""
        self.cycle_s = cycle_s
        self.eskf.warm(cycle_s)

    def reset_estimator(self) -> None:
        """After an input timeout: the estimate restarts from the next sample."""
        self._initialised = False

    def _record(self, t, dt, engine_speed, isg_speed, isg_torque, fuel_injection, filled):
        """One window row: (t, dt, ω_ICE, ω_ISG, T_ISG, T̂_damper, fired, filled, valid, T̂_spring);
        `filled` is FILLED_ENGINE | FILLED_ISG for the channels whose frame was lost (estimated
        values); T̂_spring the elastic part T(θ̂), which the resonance search uses."""
        fired = bool(fuel_injection) if fuel_injection is not None else \
            engine_speed * RPM_PER_RAD_S >= self.start_config.fired_fraction * self.start_config.idle_speed_rpm
        eskf = self.eskf
        damper, spring = eskf.torques()
        row = (t, dt, engine_speed, isg_speed, isg_torque, damper, fired, filled, eskf.valid, spring)
        self._history.append(row)
        if self._window is not None:
            self._window.append(row)
        return row

    def feed(self, sample: Sample) -> list:
        """Process one sample; returns the events it caused (StartBegun/StartReport/StartAborted).

        A partial sample (one input frame lost: its channel NaN) updates the ESKF with what
        arrived; the window records the ESKF's estimate of the lost speed (the ISG torque held)
        and flags it, so the learning treats it as unknown."""
        events = []
        has_engine, has_isg = math.isfinite(sample.engine_speed), math.isfinite(sample.isg_speed)
        if not self._initialised:
            if not (has_engine and has_isg):
                return events               # the estimate starts from a complete sample
            self.eskf.reset(sample.engine_speed, sample.isg_speed)
            self._initialised = True
            # (after a restart, the time since the first sample: the clock stays continuous)
            if self._t_origin is None:
                self._t_origin = sample.t
            self._clock = sample.t - self._t_origin
        else:
            # the detector runs on the samples' own clock (sequence × cycle), not on arrival
            # times, so jitter cannot move a start window by a sample; and from the first sample,
            # not from the log's epoch, so that the same frames give the same windows whenever they
            # were recorded (at 3.5e7 s, ~1 year, a double resolves 7.5e-9 s: summed from there, the
            # 10 ms steps crossed the 0.1 s rest hold a sample early or late by the date alone)
            self._clock += sample.dt
        cycle = sample.cycle or self.cycle_s or sample.dt
        if cycle != self.cycle_s:
            self.set_input_cycle(cycle)
        prev = self._history[-1] if self._history else None
        isg_torque = sample.isg_torque if has_isg else (prev[4] if prev is not None else 0.0)
        fuel = sample.fuel_injection if has_engine else self._fuel
        n = 1 if sample.dt == cycle else max(1, round(sample.dt / cycle))
        if n > 1:   # lost samples: predict across them, then a normal step over the last cycle
            self.eskf.predict((n - 1) * cycle, isg_torque)
            if prev is not None:    # interpolated rows keep the window uniformly sampled
                ends = (sample.engine_speed if has_engine else prev[2], sample.isg_speed if has_isg else prev[3],
                        isg_torque)
                for k in range(1, n):
                    w = k / n
                    self._record(prev[0] + k * cycle, cycle, *((1 - w) * prev[c] + w * end for c, end in
                                                               zip((2, 3, 4), ends)),
                                 fuel, FILLED_ENGINE | FILLED_ISG)
        self.eskf.step(cycle, isg_torque, sample.engine_speed, sample.isg_speed)
        engine_speed, isg_speed = sample.engine_speed, sample.isg_speed
        if not (has_engine and has_isg):            # a lost speed: the ESKF's estimate of it
            est_engine, est_isg = self.eskf.mean_speeds
            engine_speed = engine_speed if has_engine else est_engine
            isg_speed = isg_speed if has_isg else est_isg
        self._fuel = fuel
        self.last_t = sample.t
        row = self._record(sample.t, cycle, engine_speed, isg_speed, isg_torque, fuel,
                           (0 if has_engine else FILLED_ENGINE) | (0 if has_isg else FILLED_ISG))
        was_armed = self.detector.phase == "armed"
        change = self.detector.update(self._clock, engine_speed * RPM_PER_RAD_S, isg_torque, fuel)
        torque, valid = row[5], row[8]          # the ESKF's T̂_damper and validity of this step
        if abs(torque) > 10.0 and valid:
            self._flank = 1.0 if torque > 0 else -1.0
        if self.detector.phase == "armed" and not was_armed:
            # engine at rest: the chain is unloaded and the teeth rest on the flank the last
            # torque pushed them to, so the twist restarts there (±θg; 0 if unknown).  This also
            # clears any drift or saturation of the last run.  (Restarting at 0, mid-gap, costs
            # ~27 N·m of bias during the next crank: θg·Keq.)
            self.eskf.reset(engine_speed, isg_speed, self._flank * self.model.backlash_angle)
        if change == "begin":
            # at rest the engine rocks in its compression wells and the teeth may rattle to
            # either flank: let the filter relocate the twist anywhere across the gap
            self.eskf.widen_twist(2.0 * self.model.backlash_angle)
            self.start_id += 1
            self._taint = None
            self.state = EcuState.START_IN_PROGRESS
            self.faults &= ~FaultFlag.START_ABORTED
            keep = max(1, round(self.start_config.pre_trigger_s / cycle)) + 1
            self._window = list(self._history)[-keep:]
            self._t_begin = self._window[0][0]
            events.append(StartBegun(self.start_id, sample.t))
        elif change == "end":
            self.state = EcuState.ANALYSING
            self._finished = (self._window, sample.t, cycle)
            self._window = None
            if not self.defer_analysis:
                events += self.complete_analysis()
        elif isinstance(change, tuple):
            events.append(self._abort(sample.t, change[1]))
        elif self.state == EcuState.REPORTED and not self.detector.in_progress and self.detector.phase == "armed":
            self.state = EcuState.WAITING_FOR_START
        return events

    def prewarm(self) -> None:
        """The per-sample work once more on scratch copies (the ESKF's step with the last sample's
        inputs, its torques), changing nothing: run shortly before a tick so that the tick finds
        what it touches in the CPU's caches (EcuService.run's prewarm_s)."""
        if not (self._initialised and self._history):
            return
        row = self._history[-1]
        self.eskf.dry_step(row[1], row[4], row[2], row[3])
        self.eskf.torques()

    def abort(self, t: float, reason: str):
        """Input timeout or other outside reason; returns a StartAborted or None."""
        change = self.detector.abort(reason)
        self.reset_estimator()
        return self._abort(t, reason) if change else None

    def _abort(self, t, reason):
        self._window = None
        self._taint = None
        self.state = EcuState.WAITING_FOR_START
        self.faults |= FaultFlag.START_ABORTED
        return StartAborted(self.start_id, t, reason)

    def complete_analysis(self) -> list:
        """Analyse the start that ended (if any): [StartReport] or []."""
        if self._finished is None:
            return []
        rows, t_end, cycle = self._finished
        self._finished = None
        return [self._finish(rows, t_end, cycle)]

    def _finish(self, rows: list, t_end: float, cycle: float) -> StartReport:
        cols = list(zip(*rows))
        window = Window(ts=cycle, t=np.array(cols[0]), engine_speed=np.array(cols[2]),
                        isg_speed=np.array(cols[3]), isg_torque=np.array(cols[4]),
                        damper_torque=np.array(cols[5]), fired=np.array(cols[6], bool),
                        filled=np.array(cols[7], bool), valid=np.array(cols[8], bool),
                        filled_engine=(np.array(cols[7], int) & FILLED_ENGINE) > 0,
                        filled_isg=(np.array(cols[7], int) & FILLED_ISG) > 0,
                        spring_torque=np.array(cols[9]))
        before, source = self.model, self.model_source
        tainted = self._taint
        if source == "blind":
            # the estimate ran on a placeholder: identify a first model from this start's samples,
            # then run its ESKF again on that model before the analysis (ecu.identify)
            found = identify(window)
            if found.model is None:
                result = analyse(window, before, self.analysis_config)
                why = f"no model: {found.reason}"
                result = replace(result, resonance=replace(result.resonance, frequency_hz=math.nan, reason=why),
                                 learning=replace(result.learning, accepted=False, reason=why),
                                 natural_frequency_hz=math.nan, damping_ratio=math.nan,
                                 reasons=(f"no resonance: {why}", f"learning rejected: {why}"))
            else:
                before, source, self.assumptions = found.model, "identified", found.assumptions
                window = reestimate(window, before, self.tuning)
                result = analyse(window, before, self.analysis_config)
                if result.learning.accepted:
                    # the first model is rough (its J_ICE a guess): once more on what the start
                    # taught, so that its torque estimate and scalogram are the drivetrain's
                    before = with_learned(before, result.learning.params())
                    window = reestimate(window, before, self.tuning)
                    result = analyse(window, before, self.analysis_config)
                if result.learning.accepted and not np.all(window.valid):
                    # the observer on a model made from these very samples left the physical range
                    # (|T̂| beyond its torque limit): the sensors contradict each other, e.g. a
                    # torque in the wrong unit, which scales every learned value alike (f_n stays)
                    why = ("the model contradicts the sensors: on the model identified from this start "
                           "the torque estimate left the physical range (a signal in the wrong unit or "
                           "of another shaft?)")
                    result = replace(result, learning=replace(result.learning, accepted=False, reason=why),
                                     natural_frequency_hz=math.nan, damping_ratio=math.nan,
                                     reasons=result.reasons + (f"learning rejected: {why}",))
                if self.learn and tainted is None:      # the next start's ESKF runs on it at least
                    self._use(found.model, "identified", cycle)
        else:
            result = analyse(window, before, self.analysis_config)
        result = self._quarantine(result, tainted)
        after = before
        self.faults &= ~(FaultFlag.NO_RESONANCE | FaultFlag.LEARNING_REJECTED)
        if result.resonance.reason is not None:
            self.faults |= FaultFlag.NO_RESONANCE
        if result.learning.accepted:
            after = with_learned(before, result.learning.params())
            if self.learn:
                self._use(after, "learned", cycle)
        else:
            self.faults |= FaultFlag.LEARNING_REJECTED
        report = StartReport(self.start_id, float(window.t[0]), t_end, result, before, after, len(rows), window,
                             source, self.assumptions if source != "nominal" else ())
        self.reports.append(report)
        self.state = EcuState.REPORTED
        return report

    def _quarantine(self, result, tainted: str | None):
        """The analysis with its learned set rejected where the inputs were not trusted or the
        set jumps beyond physics (ecu.plausibility); an accepted set joins the history."""
        self._taint = None
        lr = result.learning
        why = tainted
        jump = None
        if why is None and lr.accepted:
            why = gear_ratio_reason(lr.gear_ratio, self.nominal_gear_ratio, self.plausibility)
            if why is None:
                why = jump = jump_reason(lr.params(), lr.std_errors, self.learned_history, self.plausibility)
        if jump is not None:
            # a jump is held apart; confirmed by consecutive starts that agree among themselves (a
            # drivetrain that changed: a new damper), the new level replaces the history
            self.jumped = self.jumped + [lr.params()]
            if confirmed_level(self.jumped, self.plausibility):
                self.learned_history, self.jumped = self.jumped, []
                return replace(result, reasons=result.reasons + (
                    f"learned: a new level confirmed by {self.plausibility.confirm_starts} consecutive starts "
                    f"(the last was quarantined: {jump})",))
        elif lr.accepted or tainted is None:
            self.jumped = []            # (a tainted start neither confirms nor breaks a new level)
        if why is None:
            if lr.accepted:
                self.learned_history = (self.learned_history + [lr.params()])[-self.plausibility.history:]
            return result
        learning = replace(lr, accepted=False, reason=why) if lr.accepted else lr
        return replace(result, learning=learning, natural_frequency_hz=math.nan, damping_ratio=math.nan,
                       reasons=result.reasons + (f"learning rejected: {why}",))

    def _use(self, model: DrivetrainModel, source: str, cycle: float) -> None:
        """The ESKF runs on `model` from the next sample on."""
        self.model, self.model_source = model, source
        self.eskf.set_model(model)
        self.eskf.warm(cycle)

    @property
    def in_progress(self) -> bool:
        return self.detector.in_progress

    @property
    def oldest_kept_t(self) -> float | None:
        """Time (s) of the oldest sample that a report still to come can hold in its window: the
        start awaiting analysis, the one in progress, else the pre-trigger history; None before
        any sample.  What a streamed replay must still keep of the log (tools.replay)."""
        for rows in (self._finished[0] if self._finished is not None else None, self._window, self._history):
            if rows:
                return rows[0][0]
        return None

    @property
    def estimating(self) -> bool:
        """The ESKF runs on current data (False until the first sample and after a timeout)."""
        return self._initialised
