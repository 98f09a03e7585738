"""Shared test set-up: tests/ is on sys.path for the helpers (`pairs`), and the markers.

Tests are laid out by layer (tests/wire, control, net, logs, sim, services, app, devices,
sim_backends). `slow` marks tests that start several processes; `-m "not slow"` skips them.
"""

from __future__ import annotations

import sys
from pathlib import Path

TESTS = Path(__file__).resolve().parent
if str(TESTS) not in sys.path:
    sys.path.insert(0, str(TESTS))
