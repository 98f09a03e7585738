"""Write (or check) the golden results: `ammt sim --json` summaries for every scheme x task x
env at 0, 50 and 250 ms with two seeds, and a digest of the tick channels of one logged run.

    python scripts/goldens.py            # check against tests/goldens/ (exit 1 on a change)
    python scripts/goldens.py --write    # regenerate (say why in the commit)

A change that alters results on purpose regenerates the goldens in the same commit.
`tests/test_goldens.py` runs the same comparison in the suite.
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import io
import json
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
GOLDENS = ROOT / "tests" / "sim" / "goldens"
SCHEMES = ("adaptive", "mmt", "mmt-fmu", "direct")
TASKS = ("press", "slide")
ENVS = ("linear", "quadratic", "hunt-crossley", "silicone")
DELAYS_MS = (0, 50, 250)
SEEDS = (0, 1)
WALL_FIELDS = ("realtime_factor", "wall_time_s", "output", "log")
"""Dropped before comparing: wall time, and where this run wrote (a temporary folder)."""
TICK_RUN = ("adaptive", "press", "quadratic", 50, 0)
TICK_TOPICS = ("/master/tick", "/slave/tick")


def cases() -> list[tuple[str, str, str, int, int]]:
    return [
        (s, t, e, d, seed)
        for s in SCHEMES
        for t in TASKS
        for e in ENVS
        for d in DELAYS_MS
        for seed in SEEDS
    ]


def case_id(case: tuple) -> str:
    s, t, e, d, seed = case
    return f"{s}-{t}-{e}-{d}ms-seed{seed}"


def _cli_main():
    if str(ROOT) not in sys.path:
        sys.path.insert(0, str(ROOT))
    from bridge.app.cli import main

    return main


def sim_summary(case: tuple, out_dir: Path, log: bool = False) -> dict:
    """`ammt sim ... --json` run in this process; the wall-time fields dropped."""
    s, t, e, d, seed = case
    argv = [
        "sim",
        "--scheme",
        s,
        "--task",
        t,
        "--env",
        e,
        "--delay-ms",
        str(d),
        "--seed",
        str(seed),
        "--json",
        "--no-plot",
        "--out",
        str(out_dir),
        "--force",  # one directory for every case
    ]
    if not log:
        argv.append("--no-log")
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = _cli_main()(argv)
    if rc != 0:
        raise RuntimeError(f"ammt {' '.join(argv)} exited {rc}")
    summary = json.loads(buf.getvalue().strip().splitlines()[-1])
    for k in WALL_FIELDS:
        summary.pop(k, None)
    # the recorded series too (9 significant digits, as series.csv writes them)
    summary["series_sha256"] = hashlib.sha256((out_dir / "series.csv").read_bytes()).hexdigest()
    return summary


def tick_digest(log_path: Path) -> dict:
    """Per tick topic: the number of records and the SHA-256 of their bytes in order, each
    record as the old layout stored it (`msgpack.packb(record.row())`): the columnar
    batches are decoded (`bridge.logs.reader.tick_columns`) and every row re-packed, so
    the digest of a columnar log equals that of the per-record log it replaced."""
    import msgpack

    from bridge.logs.columns import row_tuples
    from bridge.logs.reader import read_log, tick_columns
    from bridge.logs.session import TICKS

    msgs = read_log(log_path)[0]
    out = {}
    for t in TICK_TOPICS:
        h = hashlib.sha256()
        n = 0
        for row in row_tuples(TICKS[t], tick_columns(msgs, t)):
            data = msgpack.packb(row)
            h.update(len(data).to_bytes(4, "little"))
            h.update(data)
            n += 1
        out[t] = {"records": n, "sha256": h.hexdigest()}
    return out


def compute() -> tuple[dict, dict]:
    summaries = {}
    with tempfile.TemporaryDirectory() as tmp:
        for i, case in enumerate(cases()):
            summaries[case_id(case)] = sim_summary(case, Path(tmp) / str(i))
            print(f"\r{i + 1}/{len(cases())}", end="", file=sys.stderr, flush=True)
        print(file=sys.stderr)
        out = Path(tmp) / "ticks"
        summary = sim_summary(TICK_RUN, out, log=True)
        ticks = {"case": case_id(TICK_RUN), "summary": summary, **tick_digest(out / "run.mcap")}
    return summaries, ticks


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--write", action="store_true", help="regenerate tests/goldens/")
    args = ap.parse_args()
    summaries, ticks = compute()
    if args.write:
        GOLDENS.mkdir(parents=True, exist_ok=True)
        (GOLDENS / "sim_summaries.json").write_text(json.dumps(summaries, indent=1) + "\n")
        (GOLDENS / "ticks.json").write_text(json.dumps(ticks, indent=1) + "\n")
        print(f"wrote {len(summaries)} summaries and the tick digest to {GOLDENS}")
        return 0
    old = json.loads((GOLDENS / "sim_summaries.json").read_text())
    old_ticks = json.loads((GOLDENS / "ticks.json").read_text())
    bad = [k for k in old if old[k] != summaries.get(k)]
    if bad or old_ticks != ticks:
        print(
            f"changed: {len(bad)} summaries {bad[:5]}; ticks "
            f"{'same' if old_ticks == ticks else 'differ'}"
        )
        return 1
    print(f"identical: {len(old)} summaries and the tick channels")
    return 0


if __name__ == "__main__":
    sys.exit(main())
