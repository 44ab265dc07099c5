"""End to end: a real start through two processes on a real bus, and learning across starts."""
from __future__ import annotations

import json

import numpy as np

from ecu.service import SEND_OFFSET_S
from plant.model import drivetrain_mode, reduce_to_2dof
from plant.params import Drivetrain


def _window_rmse(frames, t0, t1):
    truth = [(t, v["DamperTorqueTrue"]) for t, v in frames["PlantTruth"] if t0 <= t <= t1]
    est = [(t, v["DamperTorqueEst"]) for t, v in frames["EcuTorqueEstimate"] if t0 <= t <= t1]
    tt = np.array([t for t, _ in truth])
    tv = np.array([v for _, v in truth])
    # the newest truth frame the ECU had: it drains at the tick's deadline, sends SEND_OFFSET_S later
    idx = np.clip(np.searchsorted(tt, [t - SEND_OFFSET_S for t, _ in est]) - 1, 0, len(tt) - 1)
    err = np.array([v for _, v in est]) - tv[idx]
    return float(np.sqrt(np.mean(err ** 2))), float(np.max(np.abs(tv)))


def test_one_start_gives_result_frames(live):
    ecu = live.ecu("--max-starts", "1")
    plant = live.plant("--starts", "1", "--idle", "0.3")
    report = ecu.wait_for("report", 30)
    assert ecu.wait(10) == 0
    plant.wait(20)
    f_n = drivetrain_mode(Drivetrain()).natural_frequency_hz          # 14.53 Hz
    res = live.frames["EcuResonance"]
    assert len(res) == 1
    f_res = res[0][1]["ResonanceFrequency"]
    assert abs(f_res / f_n - 1) < 0.02, f"resonance {f_res} Hz vs 6-DOF {f_n} Hz"
    assert abs(res[0][1]["NaturalFrequency"] / f_n - 1) < 0.02
    assert "EcuResonanceBand" in live.frames and "EcuLearnedParams1" in live.frames
    band = live.frames["EcuResonanceBand"][0][1]
    assert band["FrequencyBandLow"] < f_res < band["FrequencyBandHigh"]
    # The ESKF tracks the true damper torque.  Bound: measured 9.2 N·m = 3.3 % of the 278 N·m
    # peak on a first start with the nominal parameters (tools.demo); 6 % leaves room for the
    # 20 ms-vs-10 ms alignment and a loaded machine, and fails on a broken estimator (~20 %).
    rmse, peak = _window_rmse(live.frames, report["t_start"], report["t_end"])
    assert rmse < 0.06 * peak, f"damper-torque RMSE {rmse:.2f} N·m, peak {peak:.0f} N·m"
    # status frames: state value table and counters are there, no overruns reported
    status = [v for _, v in live.frames["EcuStatus"]]
    assert status and {int(s["EcuState"]) for s in status} <= {0, 1, 2, 3, 4}
    assert all(int(s["RejectedFrames"]) == 0 for s in status)


def test_learning_from_20_percent_off(live, tmp_path):
    nominal = reduce_to_2dof(Drivetrain())
    off = {"keq": nominal.keq * 1.2, "gear_ratio": nominal.gear_ratio * 1.2,
           "inertia_isg": nominal.inertia_isg * 1.2, "inertia_ice": nominal.inertia_ice * 1.2}
    params = tmp_path / "off.json"
    params.write_text(json.dumps(off))
    store = tmp_path / "store.db"
    # the paper's premise, all four off, i included: the ECU's design-datum check on i is off
    ecu = live.ecu("--max-starts", "2", "--params", str(params), "--store", str(store), "--gear-ratio-tolerance", "0")
    live.plant("--starts", "2", "--idle", "0.5")
    first = ecu.wait_for("report", 30)
    second = ecu.wait_for("report", 30, predicate=lambda e: e["start_id"] == 2)
    assert ecu.wait(10) == 0
    rmse1, _ = _window_rmse(live.frames, first["t_start"], first["t_end"])
    rmse2, _ = _window_rmse(live.frames, second["t_start"], second["t_end"])
    assert first["params_accepted"], first["reasons"]
    assert abs(first["gear_ratio"] / nominal.gear_ratio - 1) < 0.005
    assert rmse2 < 0.5 * rmse1, f"RMSE first start {rmse1:.2f} N·m, after learning {rmse2:.2f} N·m"
    # the store holds the learned set; a restarted ECU starts from it
    from ecu.store import read_store
    saved = read_store(store)
    assert saved["learned"] is not None and [r["start_id"] for r in saved["starts"]] == [1, 2]
    again = live.ecu("--params", str(params), "--store", str(store))
    ready = again.wait_for("ready", 10)
    assert (ready["interface"], ready["channel"]) == ("udp_multicast", live.group)   # not "unknown"
    assert ready["from_store"] is True
    assert abs(ready["model"]["gear_ratio"] / nominal.gear_ratio - 1) < 0.005
