"""The public Python API of the README's "Python API" section: tools.analyze.analyze,
tools.decode.decode_arrays, ecu.analyse_arrays, plant.describe."""
import contextlib
import io
import json
import math
import subprocess
import sys
import warnings

import cantools
import numpy as np
import pytest

import dbc
import ecu
import plant
from dbc.errors import UsageError
from ecu.model import DrivetrainModel
from plant.simulate import simulate
from tools.analyze import StartResult, analyze, analyze_logs
from tools.analyze import main as analyze_main
from tools.decode import decode_arrays
from tools.logio.base import LogError
from tools.logio.readers import iter_can_messages

from test_analyze import ROOT, plant_log

RAD_S_PER_RPM = 2.0 * math.pi / 60.0


@pytest.fixture(scope="module")
def log2(tmp_path_factory):
    return plant_log(tmp_path_factory.mktemp("api") / "two.log")


def cli_json(path, *args):
    out = path.parent / "cli.json"
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        rc = analyze_main([str(path), *args, "--json", str(out), "-q"])
    assert rc == 0
    return json.loads(out.read_text())


def numbers(d):
    return {k: v for k, v in d.items() if k != "analysis_ms"}


# ---- tools.analyze.analyze ----------------------------------------------------------------
def test_analyze_returns_the_cli_json_starts(log2):
    starts = analyze(log2)
    assert starts and all(isinstance(s, StartResult) for s in starts)
    want = cli_json(log2)["starts"]
    assert [list(s.to_dict()) for s in starts] == [list(w) for w in want]      # same keys, same order
    assert [numbers(s.to_dict()) for s in starts] == [numbers(w) for w in want]
    assert starts[0].source == str(log2) and starts[0].report.window is not None


def test_analyze_takes_lists_databases_dicts_and_models(log2):
    ref = [numbers(s.to_dict()) for s in analyze(str(log2))]
    contract = {"engine_speed": "EngineData.EngineSpeed", "motor_speed": "IsgData.IsgSpeed",
                "motor_torque": "IsgData.IsgTorque"}
    for kwargs in ({"dbc": dbc.load()}, {"dbc": dbc.DBC_PATH}, {"params": {}}, {"params": DrivetrainModel()},
                   {"mapping": contract}):
        got = [numbers(s.to_dict()) for s in analyze([log2], **kwargs)]
        assert got == ref, kwargs
    two = analyze([log2, log2])
    assert [s.start_id for s in two] == [1, 2, 3, 4] and {s.source for s in two} == {str(log2)}


def test_analyze_options_and_the_full_result(log2):
    fixed = analyze(log2, learn=False, vpo=10)
    assert len(fixed) == 2 and all(s.report.model_before == DrivetrainModel() for s in fixed)   # never switched
    result = analyze_logs(log2)
    assert result.inputs["mode"] == "contract" and result.frames["decoded"] > 0 and result.why_no_start is None


def test_analyze_raises_the_cli_errors(log2, tmp_path):
    with pytest.raises(LogError, match="no such file"):
        analyze(tmp_path / "missing.log")
    with pytest.raises(UsageError, match="no signal"):
        analyze(log2, mapping={"engine_speed": "EngineData.NoSuchSignal"})
    with pytest.raises(UsageError, match="unknown key"):
        analyze(log2, params={"bogus": 1.0})
    with pytest.raises(UsageError, match="--vpo"):
        analyze(log2, vpo=0)
    with pytest.raises(TypeError):
        analyze(log2, no_such_option=1)
    bare = tmp_path / "bare.log"                     # candump without timestamps
    bare.write_text("vcan0 100#0011223344556677\n" * 3)
    with pytest.raises(UsageError, match="no timestamps"), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        analyze(bare)


# ---- tools.decode.decode_arrays ------------------------------------------------------------
def test_decode_arrays_equal_cantools(log2):
    db = dbc.load()
    arrays = decode_arrays(log2, db)
    assert set(arrays) == {"EngineData", "IsgData", "PlantTruth"}
    rows = {name: 0 for name in arrays}
    for m in iter_can_messages([log2]):
        msg = db.get_message_by_frame_id(m.arbitration_id)
        want = db.decode_message(m.arbitration_id, bytes(m.data), decode_choices=False)
        cols, k = arrays[msg.name], rows[msg.name]
        assert cols["timestamp"][k] == m.timestamp
        for name, value in want.items():
            got = cols[name][k].item()
            assert got == value and type(got) is type(value), (msg.name, name, k, got, value)
        rows[msg.name] += 1
    assert rows == {name: cols["timestamp"].size for name, cols in arrays.items()}
    assert list(arrays["IsgData"]) == ["timestamp"] + [s.name for s in db.get_message_by_name("IsgData").signals]
    same = decode_arrays([str(log2)], str(dbc.DBC_PATH), chunk_size=1000)     # chunks joined, a path
    assert all(np.array_equal(same[n][c], arrays[n][c]) for n in arrays for c in arrays[n])


def test_decode_arrays_as_dataframes(log2, monkeypatch):
    arrays = decode_arrays(log2, dbc.load())
    with monkeypatch.context() as m:
        m.setitem(sys.modules, "pandas", None)          # as on a machine without pandas
        with pytest.raises(ImportError, match="pip install pandas"):
            decode_arrays(log2, dbc.load(), as_dataframes=True)
    pytest.importorskip("pandas")
    frames = decode_arrays(log2, dbc.load(), as_dataframes=True)
    for name, cols in arrays.items():
        assert list(frames[name].columns) == list(cols)
        for c, values in cols.items():
            assert np.array_equal(frames[name][c].to_numpy(), values)


def test_decode_arrays_errors(log2, tmp_path):
    with pytest.raises(UsageError):
        decode_arrays(log2, tmp_path / "missing.dbc")
    with pytest.raises(LogError):
        decode_arrays(tmp_path / "missing.log", dbc.load())


# ---- ecu.analyse_arrays --------------------------------------------------------------------
@pytest.fixture(scope="module")
def simulated():
    samples = list(simulate(plant.PlantParams(), starts=2, idle_s=0.3, cycle_s=0.01, initial_rest_s=0.2))
    cols = {k: np.array([getattr(s, k) for s in samples]) for k in
            ("t", "engine_speed_rpm", "isg_speed_rpm", "isg_torque_nm", "fuel_injection")}
    return samples, cols


def test_analyse_arrays_equals_the_pipeline_fed_sample_by_sample(simulated):
    samples, c = simulated
    pipe = ecu.EcuPipeline()
    pipe.set_input_cycle(0.01)
    for k, s in enumerate(samples):
        pipe.feed(ecu.Sample(s.t, 0.01, s.engine_speed_rpm * RAD_S_PER_RPM, s.isg_speed_rpm * RAD_S_PER_RPM,
                             s.isg_torque_nm, s.fuel_injection, k, cycle=0.01))
    want = [numbers(r.to_dict()) for r in pipe.reports]
    got = ecu.analyse_arrays(c["t"], c["engine_speed_rpm"] * RAD_S_PER_RPM, c["isg_speed_rpm"] * RAD_S_PER_RPM,
                             c["isg_torque_nm"], fuel_injection=c["fuel_injection"])
    assert len(want) == 2 and [numbers(r.to_dict()) for r in got] == want
    truth = plant.describe()["drivetrain_mode"]["natural_frequency_hz"]
    assert abs(got[-1].analysis.natural_frequency_hz / truth - 1) < 0.05


def test_analyse_arrays_lost_samples_and_bad_input(simulated):
    _, c = simulated
    e, i = c["engine_speed_rpm"] * RAD_S_PER_RPM, c["isg_speed_rpm"] * RAD_S_PER_RPM
    e = e.copy()
    e[::37] = np.nan                                   # lost engine frames: partial samples
    got = ecu.analyse_arrays(c["t"], e, i, c["isg_torque_nm"], model=DrivetrainModel())
    assert len(got) == 2 and all(math.isfinite(r.analysis.natural_frequency_hz) for r in got)
    with pytest.raises(ValueError, match="uniform"):
        ecu.analyse_arrays(c["t"] ** 1.5, e, i, c["isg_torque_nm"])
    with pytest.raises(ValueError, match="motor_torque"):
        ecu.analyse_arrays(c["t"], e, i, c["isg_torque_nm"][:-1])


# ---- plant.describe ----------------------------------------------------------------------
def test_plant_describe_is_the_cli_describe(tmp_path):
    out = subprocess.run([sys.executable, "-m", "plant", "--describe"], cwd=ROOT, capture_output=True, text=True,
                         check=True, timeout=60)
    assert plant.describe() == json.loads(out.stdout)
    params = plant.describe()["params"]
    stiff = {**params, "drivetrain": {**params["drivetrain"], "K23_stage2": 2000.0}}
    d = plant.describe(stiff)
    assert d["drivetrain_mode"]["natural_frequency_hz"] > plant.describe()["drivetrain_mode"]["natural_frequency_hz"]
    path = tmp_path / "p.json"
    path.write_text(json.dumps(stiff))
    assert plant.describe(path) == d == plant.describe(plant.params_from_dict(stiff))
    with pytest.raises(plant.ParamsError):
        plant.describe({"bogus": {}})


def test_the_readme_example_runs(log2, tmp_path, monkeypatch):
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    section = text[text.index("## Python API"):]
    code = section[section.index("```python") + len("```python"):]
    code = code[:code.index("```")]
    (tmp_path / "plant.log").write_bytes(log2.read_bytes())
    monkeypatch.chdir(tmp_path)
    with contextlib.redirect_stdout(io.StringIO()) as out:
        exec(compile(code, "README.md", "exec"), {})
    assert "Hz" in out.getvalue()


def test_the_table_has_a_source_column_with_several_logs(log2, tmp_path):
    other = tmp_path / "other.log"
    other.write_bytes(log2.read_bytes())

    def table(*paths):
        with contextlib.redirect_stdout(io.StringIO()) as out, contextlib.redirect_stderr(io.StringIO()):
            assert analyze_main([*map(str, paths), "-q"]) == 0
        return [line.split() for line in out.getvalue().splitlines()]

    one = table(log2)
    assert one[0][:2] == ["start", "t_start"] and len(one) == 3
    two = table(log2, other)
    assert two[0][:3] == ["start", "source", "t_start"]
    assert [(r[0], r[1]) for r in two[1:]] == [("1", "two.log"), ("2", "two.log"), ("3", "other.log"),
                                               ("4", "other.log")]
    assert all(len(r) == len(one[1]) + 1 for r in two[1:])


def test_the_figure_says_when_where_and_what_was_learned(log2):
    import dataclasses
    from tools.plot import figure_title, params_text
    report = analyze(log2)[0].report
    title = figure_title(report, str(log2))
    assert title.startswith("start 1 · two.log · t = 0.200 s in the log")
    epoch = dataclasses.replace(report, t_start=1797611247.329, t_end=1797611248.5)
    assert "2026-12-18T16:27:27.329 UTC" in figure_title(epoch, "x.log") and "1797611247" not in figure_title(epoch)
    text = params_text(report)
    for key in ("f_n 14.5", "ζ 0.05", "Keq 158", "i 2.100", "J_ISG 0.08", "J_ICE 0.3", "accepted"):
        assert key in text, (key, text)
    a = report.analysis
    rejected = dataclasses.replace(report, analysis=dataclasses.replace(
        a, learning=dataclasses.replace(a.learning, accepted=False), reasons=("too few loaded samples (12 < 40)",)))
    assert "learned parameters rejected: too few loaded samples (12 < 40)" in params_text(rejected)


def test_the_plot_keeps_its_legends_off_the_curves(log2, tmp_path):
    """Legends sit right of the axes (they covered the ISG torque); the learned parameters are in
    a text box above the axes."""
    pytest.importorskip("matplotlib")
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from tools.plot import plot_start
    s = analyze(log2)[0]
    shown = {}
    real_close = plt.close
    monkey = pytest.MonkeyPatch()
    monkey.setattr(plt, "close", lambda fig: shown.setdefault("fig", fig))
    try:
        plot_start(tmp_path / "f.png", s.report, ecu.AnalysisConfig(),
                   s.true_torque, s.source)
    finally:
        monkey.undo()
    fig = shown["fig"]
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    for ax in fig.axes[:3]:
        legend = ax.get_legend()
        if legend is not None:
            assert legend.get_window_extent(renderer).x0 >= ax.get_window_extent(renderer).x1 - 1
    assert any("Keq" in t.get_text() for t in fig.texts)
    real_close(fig)
    assert (tmp_path / "f.png").stat().st_size > 10_000
