"""The optional compiled simulator: a regular install (`pip install .`) compiles the
simulator's per-tick modules with mypyc, when it can; everything else is in pyproject.toml.

The compiled modules are the same source as the pure-Python ones (`COMPILED`), so their
results are the same (tests/sim/test_compiled.py holds the summaries and the tick log
equal); they run the logged 10 s press about 1.25x as fast (`benchmarks/sim_speed.py`).
An editable install (`pip install -e .`) never compiles: a built module next to its source
would shadow every later edit of it. `AMMT_PURE_PYTHON=1` skips the compile too, and a
machine without a C compiler or Python's headers gets the pure-Python modules, with a
warning, instead of a failed install.
"""

from __future__ import annotations

import os
import sys

from setuptools import setup
from setuptools.command.build_ext import build_ext

COMPILED = [
    "bridge/sim/simulator.py",
    "bridge/control/master.py",
    "bridge/control/force_models.py",
    "sim_backends/haptic.py",
    "sim_backends/drivers.py",
]
"""The modules compiled: the simulator's loop and what it calls every master tick."""


def _warn(what: str) -> None:
    print(f"ammt: {what}; the pure-Python modules are used", file=sys.stderr)


def _ext_modules() -> list:
    if "bdist_wheel" not in sys.argv:  # an editable install, or only the metadata
        return []
    if os.environ.get("AMMT_PURE_PYTHON"):
        _warn("AMMT_PURE_PYTHON is set")
        return []
    try:
        from mypyc.build import mypycify

        return list(mypycify(COMPILED, opt_level="3"))
    except Exception as e:  # mypyc missing or failing: a slower install, not a failed one
        _warn(f"mypyc could not compile the simulator ({type(e).__name__}: {e})")
        return []


class OptionalBuildExt(build_ext):
    """build_ext that falls back to pure Python when the C compiler is missing or fails."""

    def run(self) -> None:
        try:
            super().run()
        except Exception as e:
            _warn(f"building the compiled simulator failed ({type(e).__name__}: {e})")
            # all or none: a module built without the shared library it imports would not
            for ext in self.extensions:
                path = self.get_ext_fullpath(ext.name)
                if os.path.exists(path):
                    os.remove(path)
            self.extensions = []


setup(ext_modules=_ext_modules(), cmdclass={"build_ext": OptionalBuildExt})
