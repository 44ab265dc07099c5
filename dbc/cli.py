"""What the command-line programs share across packages (plant and tools both import dbc):
the program name that argparse prints in usage lines."""
from __future__ import annotations

import os
import sys

# [project.scripts] of pyproject.toml: module -> console script
SCRIPTS = {"plant": "torsion-plant", "ecu": "torsion-ecu", "tools.demo": "torsion-demo",
           "tools.decode": "torsion-decode", "tools.analyze": "torsion-analyze"}


def prog(module: str) -> str:
    """``torsion-plant`` when the program runs as its console script, else ``python -m plant``."""
    script = SCRIPTS.get(module)
    name = os.path.basename(sys.argv[0]) if sys.argv and sys.argv[0] else ""
    if script and name.removesuffix(".exe").removesuffix("-script.py") == script:
        return script
    return f"python -m {module}"
