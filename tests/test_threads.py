"""python -m tools.X pins numpy's BLAS to one thread before numpy loads (tools/__init__.py), as
python -m ecu and python -m plant do; a library import leaves the caller's environment alone.
(Under ``python -m tools.X`` the package is imported while sys.argv[0] is still "-m"; the
probes below set that state by hand instead of adding a module to the tree.)"""
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
ENV = {k: v for k, v in os.environ.items() if k not in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")}


def probe(argv0: str, **env) -> list[str]:
    code = (f"import sys; sys.argv[:1] = [{argv0!r}]; import tools, os; "
            "print(os.environ.get('OPENBLAS_NUM_THREADS'), os.environ.get('OMP_NUM_THREADS'))")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env={**ENV, **env},
                         capture_output=True, text=True, timeout=60, check=True)
    return out.stdout.split()


def test_a_tools_program_pins_blas_and_a_library_import_does_not():
    assert probe("-m") == ["1", "1"]
    assert probe("my_script.py") == ["None", "None"]
    assert probe("-m", OPENBLAS_NUM_THREADS="4")[0] == "4"        # the environment still decides
