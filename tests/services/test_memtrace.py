"""The memory-growth diagnostic (`bridge.services.memtrace`)."""

from __future__ import annotations

import subprocess
import sys

from bridge.services import memtrace


def test_the_diagnostic_is_off_without_its_variable(monkeypatch):
    monkeypatch.delenv(memtrace.ENV_DIR, raising=False)
    assert memtrace.start_from_env("master") is None


def test_the_diagnostic_writes_its_reports(tmp_path, monkeypatch):
    monkeypatch.setenv(memtrace.ENV_DIR, str(tmp_path))
    monkeypatch.setenv(memtrace.ENV_EVERY, "1")
    monkeypatch.setenv(memtrace.ENV_WARMUP, "0")
    monkeypatch.setenv(memtrace.ENV_FRAMES, "2")
    code = (
        "import time\n"
        "from bridge.services.memtrace import start_from_env\n"
        "start_from_env('master')\n"
        "keep = []\n"
        "for _ in range(30):\n"
        "    keep.append([[] for _ in range(2000)])\n"
        "    time.sleep(0.1)\n"
        # until its first report is written, however slow a loaded machine is
        "import os\n"
        f"path = os.path.join({str(tmp_path)!r}, f'master-{{os.getpid()}}.txt')\n"
        "t = time.monotonic()\n"
        "def done():\n"
        "    return os.path.exists(path) and '## t' in open(path).read()\n"
        "while not done() and time.monotonic() - t < 50:\n"
        "    time.sleep(0.1)\n"
    )
    subprocess.run([sys.executable, "-c", code], timeout=90, check=True)
    (f,) = tmp_path.glob("master-*.txt")
    text = f.read_text()
    assert text.startswith("# baseline")
    assert "## t " in text and "objects grown: list +" in text
    assert "<string>" in text  # tracemalloc's site: the growing list above
