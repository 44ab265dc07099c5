"""The plant's life options (plant.wear): --wear, --step, --wear-schedule, --first-start, the truth."""
import contextlib
import io
import json

import numpy as np
import pytest

from plant.__main__ import main as plant_main
from plant.model import reduce_to_2dof
from plant.params import ParamsError, PlantParams
from plant.simulate import simulate
from plant.wear import Wear, parse_rate, parse_schedule, parse_step

KEQ0 = reduce_to_2dof(PlantParams().drivetrain).keq
SHORT = ["--idle", "0.1", "--initial-rest", "0.1"]


def run_plant(*args):
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = plant_main(list(args))
    return rc, [json.loads(line) for line in out.getvalue().splitlines()], err.getvalue()


def test_wear_moves_keq_in_the_truth_as_stated(tmp_path):
    log = tmp_path / "day.log"
    rc, events, _ = run_plant("--log", str(log), "--starts", "2", *SHORT,
                              "--wear", "keq=-8%/1000starts", "--first-start", "500")
    assert rc == 0
    truth = json.loads((tmp_path / "day.log.truth.json").read_text())
    assert [s["start_index"] for s in truth["starts"]] == [500, 501]
    for s in truth["starts"]:       # Keq of eq. (6) exactly (1 − 0.08·n/1000) times the nominal one
        assert s["keq"] == pytest.approx(KEQ0 * (1 - 0.08 * s["start_index"] / 1000), rel=1e-9)
    begun = [e for e in events if e["event"] == "start_begun"]
    assert [e["start_index"] for e in begun] == [500, 501]
    assert begun[0]["truth"]["keq"] == pytest.approx(truth["starts"][0]["keq"])
    assert begun[1]["truth"]["natural_frequency_hz"] < begun[0]["truth"]["natural_frequency_hz"]


def test_step_changes_the_physics_from_its_start_on():
    params = PlantParams()

    def twist(wear):
        samples = simulate(params, starts=2, idle_s=0.1, initial_rest_s=0.1, wear=wear)
        s = [(x.start_id, x.damper_twist_true) for x in samples]
        return {k: np.array([t for i, t in s if i == k]) for k in (1, 2)}

    plain, stepped = twist(None), twist(Wear(steps=(("keq", -0.3, 1),)))
    assert np.array_equal(plain[1], stepped[1])                 # start index 0: before the step
    n = min(len(plain[2]), len(stepped[2]))
    assert np.max(np.abs(stepped[2][:n] - plain[2][:n])) > 1e-3  # a 30 % softer damper twists more
    w = Wear(steps=(("keq", -0.3, 1),))
    assert reduce_to_2dof(w.drivetrain(params.drivetrain, 1)).keq == pytest.approx(0.7 * KEQ0, rel=1e-9)


def test_schedule_interpolates_and_combines_with_a_rate(tmp_path):
    sched = parse_schedule("start,keq,C23\n0,1.0,1.0\n100,0.9,1.5\n", "s.csv")
    w = Wear(rates_per_1000_starts=(parse_rate("C23=+10%/100starts"),), schedule=sched)
    f = w.factors(50)
    assert f["keq"] == pytest.approx(0.95) and f["C23"] == pytest.approx(1.25 * 1.05)
    assert w.factors(500)["keq"] == pytest.approx(0.9)          # held beyond its last point
    assert parse_schedule('[{"start": 0, "keq": 1}, {"start": 10, "keq": 0.5}]', "s.json")[0][2] == (1.0, 0.5)
    assert parse_step("keq=-30%@120") == ("keq", pytest.approx(-0.3), 120)


@pytest.mark.parametrize("args, message", [
    (["--wear", "keq=-8"], "expected NAME=±P%/Nstarts"),
    (["--wear", "spring=-8%/1000starts"], "unknown parameter 'spring'"),
    (["--wear", "keq=-80%/10starts", "--starts", "20"], "at start 19 the factor of keq is -0.52"),
    (["--wear", "C23=+100000%/1starts"], "drivetrain.C23 = 3401.7 is outside its physical range"),
    (["--wear", "C23=+1e9%/1starts"], "at most 1e6 per 1000 starts"),
    (["--step", "keq=-100%@3"], "more than -100 %"),
    (["--first-start", "-4"], "--first-start -4"),
])
def test_bad_life_values_exit_2_with_one_line(tmp_path, args, message):
    rc, events, err = run_plant("--log", str(tmp_path / "x.log"), *args)
    assert rc == 2 and events == []
    assert err.count("\n") == 1 and err.startswith("error: ") and message in err
    assert not (tmp_path / "x.log").exists()


def test_bad_schedule_is_a_params_error():
    for text in ("start,keq\n0,1\n0,2\n", "start,keq\n0,-1\n", '{"start": [0], "x": [1]}', "start\n1\n"):
        with pytest.raises(ParamsError):
            parse_schedule(text, "s.csv")
