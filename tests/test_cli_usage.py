"""What a new user reads and runs first (issue 16, tried as a new user): the README's usage
lines name every option of each CLI, --help names the program as it was invoked, tools.demo
refuses a bus that does not cross processes."""
import re
import subprocess
import sys
from pathlib import Path

import pytest

from test_analyze import ENV, ROOT

# options of can.cli.add_bus_arguments (the README's "Bus options are python-can's own")
BUS_OPTIONS = {"--interface", "--channel", "--bitrate", "--data-bitrate", "--timing", "--fd", "--bus-kwargs"}
UNLISTED = {"--help", "--debug"}       # every program's, said once in the README


def parsers():
    import ecu.__main__
    import plant.__main__
    import tools.analyze
    import tools.decode
    import tools.demo
    return {"ecu": ecu.__main__.build_parser(), "plant": plant.__main__.build_parser(),
            "tools.demo": tools.demo.build_parser(), "tools.analyze": tools.analyze.build_parser(),
            "tools.decode": tools.decode.build_parser()}


def readme_usage(module: str) -> str:
    """The README's usage line for ``python -m MODULE`` with its continuation lines."""
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    block = text[text.index("## Running the parts"):]
    block = block[block.index("```sh") + 5:]
    block = block[:block.index("```")]
    lines, out = block.splitlines(), []
    for i, line in enumerate(lines):
        if re.match(rf"python -m {re.escape(module)}\s", line):
            out.append(line)
            out += [ln for ln in _continuation(lines[i + 1:])]
    assert out, f"the README has no usage line for python -m {module}"
    return " ".join(out)


def _continuation(lines):
    for line in lines:
        if not line.startswith(" "):
            return
        yield line


@pytest.mark.parametrize("module", ["ecu", "plant", "tools.demo", "tools.analyze", "tools.decode"])
def test_the_readme_usage_line_names_every_option(module):
    usage = readme_usage(module)
    skip = UNLISTED if module == "tools.demo" else UNLISTED | BUS_OPTIONS     # the demo's -i/-c are its own
    missing = []
    for action in parsers()[module]._actions:
        names = list(action.option_strings)
        if not names or set(names) & skip:
            continue
        if not any(re.search(rf"(?<![\w-]){re.escape(o)}(?![\w-])", usage) for o in names):
            missing.append("/".join(names))
    assert not missing, f"README's python -m {module} line lacks {', '.join(missing)}: {usage}"


@pytest.mark.parametrize("module,script", [("plant", "torsion-plant"), ("ecu", "torsion-ecu"),
                                           ("tools.analyze", "torsion-analyze"), ("tools.decode", "torsion-decode"),
                                           ("tools.demo", "torsion-demo")])
def test_help_names_the_program_as_invoked(module, script):
    r = subprocess.run([sys.executable, "-m", module, "--help"], cwd=ROOT, env=ENV, capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 0 and r.stdout.startswith(f"usage: python -m {module} "), r.stdout[:200]
    exe = Path(sys.executable).parent / script
    if not exe.exists():
        pytest.skip(f"{script} is not installed next to {sys.executable}")
    r = subprocess.run([str(exe), "--help"], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and r.stdout.startswith(f"usage: {script} "), r.stdout[:200]


def test_demo_refuses_the_virtual_bus_at_once():
    r = subprocess.run([sys.executable, "-m", "tools.demo", "-i", "virtual"], cwd=ROOT, env=ENV,
                       capture_output=True, text=True, timeout=30)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and r.stdout == "" and len(lines) == 1, r
    assert lines[0].startswith("error: -i virtual: ") and "does not cross processes" in lines[0]
