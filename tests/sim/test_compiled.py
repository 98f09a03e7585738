"""The compiled simulator (setup.py: mypyc, in a regular install) gives the pure-Python
simulator's results bit for bit: the golden summaries of one case per scheme x task x
environment and the digest of the tick channels of the logged golden run.

The modules are compiled from this checkout into a temporary copy (the suite itself runs on
the editable, pure-Python install); skipped where mypyc or a C compiler is missing."""

from __future__ import annotations

import ast
import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

CHILD = """
import json, sys, tempfile
from pathlib import Path
import importlib.util
import bridge.sim.simulator, sim_backends.haptic
spec = importlib.util.spec_from_file_location("goldens", "scripts/goldens.py")
g = importlib.util.module_from_spec(spec); spec.loader.exec_module(g)
summaries = json.loads((g.GOLDENS / "sim_summaries.json").read_text())
ticks = json.loads((g.GOLDENS / "ticks.json").read_text())
cases = [c for c in g.cases() if g.case_id(c).endswith(tuple(sys.argv[1:]))]
tmp = Path(tempfile.mkdtemp())
diff = [g.case_id(c) for c in cases if g.sim_summary(c, tmp) != summaries[g.case_id(c)]]
tick_same = g.sim_summary(g.TICK_RUN, tmp, log=True) == ticks["summary"]
print(json.dumps({
    "modules": [bridge.sim.simulator.__file__, sim_backends.haptic.__file__],
    "cases": len(cases), "differ": diff, "ticks_same": tick_same,
}))
"""


def compiled_modules() -> list[str]:
    """setup.py's COMPILED (read, not imported: importing it would run setup())."""
    tree = ast.parse((ROOT / "setup.py").read_text())
    for node in tree.body:
        if isinstance(node, ast.Assign) and getattr(node.targets[0], "id", "") == "COMPILED":
            return list(ast.literal_eval(node.value))
    raise AssertionError("setup.py has no COMPILED list")


@pytest.mark.slow
def test_the_compiled_simulator_gives_the_golden_results(tmp_path):
    pytest.importorskip("mypyc")
    if shutil.which("cc") is None and shutil.which("gcc") is None:
        pytest.skip("no C compiler here: a regular install stays pure Python")
    for part in ("bridge", "devices", "sim_backends", "scripts", "tests/sim/goldens"):
        shutil.copytree(ROOT / part, tmp_path / part, ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(ROOT / "pyproject.toml", tmp_path)  # mypy's settings
    modules = compiled_modules()
    build = subprocess.run(
        [sys.executable, "-m", "mypyc", *modules],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert build.returncode == 0, build.stdout[-3000:] + build.stderr[-3000:]
    # one case per scheme x task x environment (50 ms, seed 0), and the logged run
    out = subprocess.run(
        [sys.executable, "-c", CHILD, "-50ms-seed0"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert all(m.endswith(".so") and m.startswith(str(tmp_path)) for m in got["modules"]), got
    assert got["cases"] == 4 * 2 * 4 and got["differ"] == [], got
    assert got["ticks_same"], got
