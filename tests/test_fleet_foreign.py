"""python -m tools.fleet on vehicles this project's plant did not make (../shared/foreign-sim):
a manifest with each batch's own DBC and signal mapping, blind and informed rows in one fleet,
and the table equal to tools.analyze's JSON for the same logs, start by start (issue 18: the
fleet runs the foreign-vehicle analysis unchanged).  Skipped where ../shared/foreign-sim is absent."""
from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from tools.fleet.table import VARYING, read_table
from tools.paper.foreign import informed_params

ROOT = Path(__file__).resolve().parents[1]
FOREIGN = ROOT.parent / "shared" / "foreign-sim"
pytestmark = pytest.mark.skipif(not FOREIGN.is_dir(), reason=f"{FOREIGN} absent (the foreign-vehicle logs)")

# (vehicle, log, informed): a two-start log of each batch blind, a one-start log informed
LOGS = (("simA", "simA06_case06_f18p40_2starts_clean", False),
        ("simA", "simA03_case03_f14p00_1start_clean", True),
        ("simB", "simB09_linD_f16p40_2starts_clean", False),
        ("simB", "simB05_case05_f18p90_1start_clean", True))


def _run(*args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", *args], cwd=ROOT, capture_output=True, text=True, timeout=300,
                          env={**os.environ, "OPENBLAS_NUM_THREADS": "1"})


def test_fleet_of_foreign_vehicles_equals_tools_analyze(tmp_path):
    rows, expected = [], {}
    for vehicle, name, informed in LOGS:
        truth = json.loads((FOREIGN / f"{name}.truth.json").read_text())
        log, dbc = FOREIGN / truth["log_file"], FOREIGN / Path(truth["dbc"]).name
        mapping = [f"{role}={sig}" for role, sig in truth["mapping"].items()]
        params = None
        if informed:        # the design data as foreign_eval gives them (Keq and the inertias 20 % low)
            params = tmp_path / f"{name}.params.json"
            params.write_text(json.dumps(informed_params(truth)))
        rows.append({"path": str(log), "vehicle": vehicle, "dbc": str(dbc), "map": ";".join(mapping),
                     "params": str(params) if params else ""})
        out = tmp_path / f"{name}.json"
        args = ["tools.analyze", str(log), "--dbc", str(dbc), "--json", str(out), "-q"]
        args += [a for m in mapping for a in ("--map", m)] + (["--params", str(params)] if params else [])
        done = _run(*args)
        assert done.returncode == 0, done.stderr
        expected[str(log)] = (vehicle, json.loads(out.read_text())["starts"], len(truth["starts"]))
    manifest = tmp_path / "fleet.csv"
    with open(manifest, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["path", "vehicle", "dbc", "map", "params"])
        w.writeheader()
        w.writerows(rows)
    table = tmp_path / "fleet_table.csv"
    done = _run("tools.fleet", "--manifest", str(manifest), "--out", str(table), "--workers", "2",
                "--no-cache", "-q")
    assert done.returncode == 0, done.stderr
    got = read_table(table)
    assert len(got) == sum(n for _, _, n in expected.values())
    for log, (vehicle, starts, n_truth) in expected.items():
        mine = sorted((r for r in got if Path(r["source"]).name == Path(log).name),
                      key=lambda r: r["start_id"])
        assert len(mine) == len(starts) == n_truth, log
        for row, start in zip(mine, starts):
            assert row["vehicle"] == vehicle
            assert row["params_accepted"] is True or row["params_accepted"] in (1, "True", "true")
            for key in ("start_id", "natural_frequency_hz", "resonance_frequency_hz", "keq", "inertia_isg",
                        "inertia_ice", "gear_ratio", "damping_ratio", "model_source"):
                assert key not in VARYING
                assert row[key] == pytest.approx(start[key], rel=1e-12) if isinstance(start[key], float) \
                    else row[key] == start[key], (log, key)
