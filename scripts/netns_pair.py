"""A master and a slave service in two network namespaces joined by a veth pair: each has
its own network stack, so the Zenoh traffic crosses a real (virtual) link instead of
loopback, and the kernel's own shaping (tbf, netem where it exists) can sit on that link.

    sudo .venv/bin/python scripts/netns_pair.py                     # 50 ms +- 5 ms shim
    sudo .venv/bin/python scripts/netns_pair.py --tbf-kbps 400      # kernel rate limit
    sudo .venv/bin/python scripts/netns_pair.py --netem "delay 50ms 5ms loss 1%"
    sudo .venv/bin/python scripts/netns_pair.py --out /tmp/nn --json

Layout: namespace `ammt-<pid>-<hex>-s` holds the slave, listening on 10.231.0.1:7447 on its
end of the veth; `ammt-<pid>-<hex>-m` holds the master, 10.231.0.2, connecting to it. Each
namespace has `lo` (up) and its veth end, no default route and no other interface, so
nothing can leave the host; the addresses exist only inside the namespaces. Both services
run as `ip netns exec NS <this python> -m bridge.cli ...`.

Options: `--delay-ms`/`--jitter-ms` set the project's link shim on both egresses (normal
jitter); `--tbf-kbps R` (or `M2S,S2M`) puts `tc qdisc add dev <veth> root tbf rate R burst
... latency ...` on the master's end (m2s) and the slave's end (s2m); `--netem "ARGS"` puts
`tc qdisc add dev <veth> root netem ARGS` on both ends instead of the shim (the shim's
defaults become 0). Whether the kernel has netem is probed first on a throw-away veth pair
inside the master's namespace; without it the run is skipped with one line and exit 0,
or, with `--netem-fallback`, run through the shim with the same delay, jitter and loss.

It prints the run's figures (one-way delay p50/p99 each way, veth and loopback byte counters,
the pair's traffic in kbit/s, the TCP connection seen in the slave's namespace, stability,
the largest |f_e| and |f_m| and df_m/dt, watchdog events, limit clamps, link-shim and tbf
counters), each check with its verdict and a last line PASS or FAIL. With `--out DIR`
both services' summary.json, series.csv, logs and MCAP files stay in DIR, with
figures.json (default: a fresh directory under /tmp).

One-way delay here is arrival minus send time over every message received (accepted or
rejected as stale), from the receivers' MCAP logs; both namespaces share one kernel, so one
CLOCK_MONOTONIC. The services' own figures (summary `m2s`/`s2m` `delay_ms_p50`) count only
accepted messages; with jitter the shim reorders (as netem does), an overtaken message is
rejected as stale, and those figures lean towards the early side: both are printed.

Exit codes: 0 PASS (or netem skipped), 1 FAIL, 2 bad option, 77 skipped: not root, no `ip`
(or no `tc` when a qdisc is asked for), or the namespaces could not be created. Everything
created (processes, namespaces and with them the veths and qdiscs) is removed in a
`finally`, on SIGINT and on SIGTERM.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import re
import secrets
import shlex
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
EXIT_PASS, EXIT_FAIL, EXIT_USAGE, EXIT_SKIP = 0, 1, 2, 77
SLAVE_ADDR, MASTER_ADDR, PREFIX_LEN = "10.231.0.1", "10.231.0.2", 30
PORT = 7447
MARGIN_N = 0.5
"""The outage tests' margin: measured force over the command limit (sensor noise)."""
F_RATE_BOUND = 400.0 + 20.0 / 0.05
"""The handle's force rate bound of the outage tests: the model rate limit (400 N/s) plus
the watchdog's ramp of the largest force (20 N over 50 ms). Measured per control period
(the outage tests floor the sample spacing at 100 us instead)."""
DELAY_EARLY_TOL_MS = 1.0
"""How much earlier than the shim's delay a one-way delay's median may be (the clocks'
alignment): earlier means the shim did not hold the messages."""
DELAY_LATE_TOL_MS = 10.0
"""How much later: the receiver's and the shim's scheduling on a loaded 2-core machine (1.5
ms measured with two such runs at once; 5.45 ms in a full test suite on two workers, 0.78
ms in the same test alone), well short of a doubled delay (+50 ms); a missed one fails the
early bound."""
PROBE_TIMEOUT_S = 10.0


class NetnsError(RuntimeError):
    """A command that builds or inspects the namespaces failed (its stderr in the text)."""


def missing_prerequisites(need_tc: bool = False) -> str | None:
    """Why this cannot run here, or None."""
    if not hasattr(os, "geteuid") or os.geteuid() != 0:
        return "needs root (network namespaces and veth pairs)"
    if shutil.which("ip") is None:
        return "needs iproute2's `ip`"
    if need_tc and shutil.which("tc") is None:
        return "needs iproute2's `tc` for a qdisc"
    return None


def sh(*cmd: str, check: bool = True) -> subprocess.CompletedProcess:
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=PROBE_TIMEOUT_S)
    if check and p.returncode != 0:
        raise NetnsError(f"`{shlex.join(cmd)}`: {(p.stderr or p.stdout).strip()}")
    return p


def parse_netem(spec: str) -> dict[str, float]:
    """delay, jitter and loss of a netem argument string, as shim settings (`delay 50ms 5ms
    loss 1%` -> delay_ms 50, jitter_ms 5, loss 0.01); ValueError for anything else."""
    units = {"s": 1e3, "ms": 1.0, "us": 1e-3, "usec": 1e-3, "msec": 1.0, "sec": 1e3}

    def t_ms(word: str) -> float:
        m = re.fullmatch(r"([0-9.]+)([a-z]*)", word)
        if not m or m.group(2) not in units:
            raise ValueError(f"not a time: {word!r}")
        return float(m.group(1)) * units[m.group(2)]

    words, out, i = spec.split(), {}, 0
    while i < len(words):
        w = words[i]
        if w == "delay" and i + 1 < len(words):
            out["delay_ms"] = t_ms(words[i + 1])
            i += 2
            if i < len(words) and re.fullmatch(r"[0-9.]+[a-z]+", words[i]):
                out["jitter_ms"] = t_ms(words[i])
                i += 1
        elif w == "loss" and i + 1 < len(words) and words[i + 1].endswith("%"):
            out["loss"] = float(words[i + 1][:-1]) / 100.0
            i += 2
        else:
            raise ValueError(f"netem word {w!r}: only `delay T [J]` and `loss P%` translate")
    return out


@dataclass
class RunOptions:
    delay_ms: float = 50.0
    jitter_ms: float = 5.0
    loss: float = 0.0
    """Shim loss each way (0 to 1); only the netem fallback sets it."""
    tbf_kbps: tuple[float, float] | None = None
    """(master's end, m2s; slave's end, s2m) kbit/s, or None."""
    tbf_at_force_N: float | None = None
    """None: the tbf is there from the start; else it is added once the slave measures this
    force (N), so the rate limit hits a pair that is pressing."""
    tbf_hold_s: float = 0.0
    """Remove the tbf again this long after adding it (0: keep it to the end)."""
    tbf_latency_ms: float = 50.0
    tbf_burst_bytes: int = 0
    """0: 10 ms of the rate, at least 3000 bytes (two full frames)."""
    netem: str | None = None
    duration_s: float = 15.0
    scheme: str = "adaptive"
    sample_s: float = 0.5
    start_timeout_s: float = 60.0

    def expected_delay_ms(self) -> float | None:
        """The configured one-way delay (shim + netem), or None where a rate limit makes
        the delay a matter of queueing."""
        if self.tbf_kbps is not None:
            return None
        extra = parse_netem(self.netem).get("delay_ms", 0.0) if self.netem else 0.0
        return self.delay_ms + extra


@dataclass
class Side:
    role: str
    ns: str
    veth: str
    addr: str


@dataclass
class NetnsPair:
    """Two namespaces and a veth pair between them; the services started in them; `close()`
    removes all of it (idempotent). Use as a context manager or call close() in a finally."""

    out: Path
    tag: str = field(default_factory=lambda: f"{os.getpid()}-{secrets.token_hex(2)}")
    made_ns: list[str] = field(default_factory=list)
    procs: dict[str, subprocess.Popen] = field(default_factory=dict)

    def __post_init__(self) -> None:
        short = self.tag.replace("-", "")[:12]  # interface names: at most 15 characters
        self.slave = Side("slave", f"ammt-{self.tag}-s", f"am{short}s", SLAVE_ADDR)
        self.master = Side("master", f"ammt-{self.tag}-m", f"am{short}m", MASTER_ADDR)
        self.out.mkdir(parents=True, exist_ok=True)

    def __enter__(self) -> NetnsPair:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def create(self) -> None:
        for side in (self.slave, self.master):
            sh("ip", "netns", "add", side.ns)
            self.made_ns.append(side.ns)
        s, m = self.slave, self.master
        sh("ip", "link", "add", s.veth, "netns", s.ns, "type", "veth", "peer", "name", m.veth,
           "netns", m.ns)  # fmt: skip
        for side in (s, m):
            sh("ip", "-n", side.ns, "link", "set", "lo", "up")
            sh("ip", "-n", side.ns, "addr", "add", f"{side.addr}/{PREFIX_LEN}", "dev", side.veth)
            sh("ip", "-n", side.ns, "link", "set", side.veth, "up")
        routes = (
            sh("ip", "-n", m.ns, "route", "show").stdout
            + sh("ip", "-n", s.ns, "route", "show").stdout
        )
        if "default" in routes:  # never: a fresh namespace has none; checked all the same
            raise NetnsError(f"a default route in a fresh namespace: {routes!r}")

    def has_netem(self) -> tuple[bool, str]:
        """Whether `tc ... netem` works here, tried on a throw-away veth pair inside the
        master's namespace (removed again): (True, "") or (False, tc's error)."""
        ns = self.master.ns
        sh("ip", "-n", ns, "link", "add", "probe0", "type", "veth", "peer", "name", "probe1")
        try:
            p = sh("tc", "-n", ns, "qdisc", "add", "dev", "probe0", "root", "netem",
                   "delay", "1ms", check=False)  # fmt: skip
            return p.returncode == 0, (p.stderr or p.stdout).strip()
        finally:
            sh("ip", "-n", ns, "link", "del", "probe0", check=False)

    def qdisc(self, side: Side, *args: str) -> None:
        sh("tc", "-n", side.ns, "qdisc", "add", "dev", side.veth, "root", *args)

    def qdisc_stats(self, side: Side) -> list[dict]:
        p = sh("tc", "-n", side.ns, "-s", "-j", "qdisc", "show", "dev", side.veth, check=False)
        try:
            return json.loads(p.stdout) if p.returncode == 0 else []
        except ValueError:
            return []

    def counters(self, side: Side, dev: str | None = None) -> dict[str, int]:
        p = sh("ip", "-n", side.ns, "-j", "-s", "link", "show", "dev", dev or side.veth)
        st = json.loads(p.stdout)[0]["stats64"]
        return {
            f"{d}_{k}": int(st[d][k]) for d in ("rx", "tx") for k in ("bytes", "packets", "dropped")
        }

    def connections(self, side: Side) -> list[tuple[str, str]]:
        """Established TCP connections in a namespace: (local, peer) address:port pairs."""
        p = sh("ip", "netns", "exec", side.ns, "ss", "-Htn", "state", "established", check=False)
        out = []
        for line in p.stdout.splitlines():
            w = line.split()
            if len(w) >= 4:
                out.append((w[-2], w[-1]))
        return out

    def spawn(self, side: Side, args: list[str]) -> subprocess.Popen:
        log = open(self.out / f"{side.role}.log", "w")
        try:
            p = subprocess.Popen(
                ["ip", "netns", "exec", side.ns, sys.executable, "-m", "bridge.cli", side.role,
                 *args],
                stdout=log,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                cwd=ROOT,
                env={**os.environ, "PYTHONUNBUFFERED": "1"},
            )  # fmt: skip
        finally:
            log.close()
        self.procs[side.role] = p
        return p

    def log_text(self, role: str) -> str:
        with contextlib.suppress(OSError):
            return (self.out / f"{role}.log").read_text()
        return ""

    def stop(self, role: str, timeout_s: float = 15.0) -> int | None:
        """SIGINT, then SIGKILL after timeout_s; the exit code (None: had to be killed)."""
        p = self.procs.get(role)
        if p is None:
            return None
        if p.poll() is None:
            p.send_signal(signal.SIGINT)
        try:
            return p.wait(timeout_s)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()
            return None

    def close(self) -> None:
        for role in ("master", "slave"):
            self.stop(role, 10.0)
        for ns in reversed(self.made_ns):
            # anything still inside (there should be nothing) goes with the namespace
            pids = sh("ip", "netns", "pids", ns, check=False).stdout.split()
            for pid in pids:
                with contextlib.suppress(OSError, ValueError):
                    os.kill(int(pid), signal.SIGKILL)
            sh("ip", "netns", "del", ns, check=False)  # takes its veth end and qdiscs along
        self.made_ns.clear()


def write_link_config(path: Path, settings: dict[str, float]) -> Path:
    path.write_text("[link]\n" + "".join(f"{k} = {float(v)!r}\n" for k, v in settings.items()))
    return path


WATCHER = """
import sys, time
from bridge.net.transport import TransportConfig, open_session
pair, endpoint = sys.argv[1:3]
s = open_session(TransportConfig(pair=pair, connect=(endpoint,)))
try:
    while True:
        for r in s.get(f"ammt/{pair}/slave/status", timeout=2.0):
            if r.ok is not None:
                print(r.ok.payload.to_bytes().decode(), flush=True)
            break
        time.sleep(0.1)
except (KeyboardInterrupt, BrokenPipeError):
    pass
finally:
    s.close()
"""
"""Prints the slave's status (one JSON line) every 0.1 s; run inside the slave's namespace
(its queries go over that namespace's lo, never over the veth)."""


class Watcher:
    """The slave's status, polled by `WATCHER` in the slave's namespace; `latest` is the
    newest answer (a dict) or None."""

    def __init__(self, pair: NetnsPair, name: str, endpoint: str) -> None:
        self.latest: dict | None = None
        self.started = time.monotonic()
        self.answers: list[tuple[float, float]] = []
        """(monotonic arrival, f_e) of every answer: when the watcher saw what, for a run
        whose limit came late or never."""
        self.proc = subprocess.Popen(
            ["ip", "netns", "exec", pair.slave.ns, sys.executable, "-c", WATCHER, name, endpoint],
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL,
            stdin=subprocess.DEVNULL,
            cwd=ROOT,
            text=True,
        )
        self.thread = threading.Thread(target=self._read, daemon=True)
        self.thread.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            with contextlib.suppress(ValueError):
                self.latest = json.loads(line)
                self.answers.append((time.monotonic(), float(self.latest.get("f_e", 0.0))))

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.thread.join(5)


def tbf_args(kbps: float, opts: RunOptions) -> list[str]:
    burst = opts.tbf_burst_bytes or max(3000, int(kbps * 125 * 0.010))
    return ["tbf", "rate", f"{kbps:g}kbit", "burst", str(burst), "latency",
            f"{opts.tbf_latency_ms:g}ms"]  # fmt: skip


def add_tbf(pair: NetnsPair, opts: RunOptions) -> None:
    assert opts.tbf_kbps is not None
    for side, kbps in zip((pair.master, pair.slave), opts.tbf_kbps, strict=True):
        pair.qdisc(side, *tbf_args(kbps, opts))


def remove_qdiscs(pair: NetnsPair) -> None:
    for side in (pair.master, pair.slave):
        sh("tc", "-n", side.ns, "qdisc", "del", "dev", side.veth, "root")


def run_on(pair: NetnsPair, opts: RunOptions) -> dict:
    """Start the slave, then the master (which stops by itself after the task or
    `duration_s`), shape the veth as asked, sample its counters while the master runs, stop
    the slave; returns the figures (`figures()`). The namespaces must exist
    (`pair.create()`); the caller closes the pair."""
    out = pair.out
    if opts.netem:
        for side in (pair.master, pair.slave):
            pair.qdisc(side, "netem", *opts.netem.split())
    if opts.tbf_kbps is not None and opts.tbf_at_force_N is None:
        add_tbf(pair, opts)
    link = {"delay_ms": opts.delay_ms, "jitter_ms": opts.jitter_ms, "loss": opts.loss}
    name = f"nn{pair.tag.replace('-', '')}"
    # the veth's addresses are off loopback, where a pair without a key or TLS needs
    # --insecure; these namespaces hold nothing else (no route, no other interface)
    common = ["--pair", name, "--scheme", opts.scheme, "--insecure"]
    endpoint = f"tcp/{SLAVE_ADDR}:{PORT}"
    before = {s.role: pair.counters(s) for s in (pair.master, pair.slave)}
    lo_before = {s.role: pair.counters(s, "lo") for s in (pair.master, pair.slave)}
    pair.spawn(
        pair.slave,
        [*common, "-c", str(write_link_config(out / "slave-link.toml", link)), "--listen",
         endpoint, "--out", str(out / "slave"), "--log", str(out / "slave.mcap")],
    )  # fmt: skip
    t_end = time.monotonic() + opts.start_timeout_s
    while "ready on" not in pair.log_text("slave"):
        if pair.procs["slave"].poll() is not None or time.monotonic() > t_end:
            raise NetnsError(f"the slave did not start: {pair.log_text('slave')[-2000:]}")
        time.sleep(0.05)
    watcher = watched = None
    if opts.tbf_kbps is not None and opts.tbf_at_force_N is not None:
        watcher = watched = Watcher(pair, name, endpoint)
    pair.spawn(
        pair.master,
        [*common, "-c", str(write_link_config(out / "master-link.toml", link)), "--connect",
         endpoint, "--duration", f"{opts.duration_s:g}", "--out", str(out / "master"), "--log",
         str(out / "master.mcap")],
    )  # fmt: skip
    samples: list[tuple[float, dict, dict]] = []
    conns: list[tuple[str, str]] = []
    events: list[tuple[str, float]] = []
    qdiscs: dict[str, list[dict]] = {}
    t_shaped: float | None = None
    if opts.tbf_kbps is not None and watcher is None:
        t_shaped = time.monotonic()
        events.append(("tbf from the start", t_shaped))
    master = pair.procs["master"]
    t_end = time.monotonic() + opts.duration_s + opts.start_timeout_s
    try:
        while master.poll() is None and time.monotonic() < t_end:
            now = time.monotonic()
            samples.append((now, pair.counters(pair.master), pair.counters(pair.slave)))
            if not any(peer.startswith(f"{MASTER_ADDR}:") for _, peer in conns):
                conns += [c for c in pair.connections(pair.slave) if c not in conns]
            st = watcher.latest if watcher is not None else None
            if (
                watcher is not None
                and st is not None
                and st.get("f_e", 0.0) >= (opts.tbf_at_force_N or 0.0)
            ):
                watcher.close()
                watcher = None
                add_tbf(pair, opts)
                t_shaped = time.monotonic()
                events.append((f"tbf added at slave f_e {st['f_e']:.2f} N", t_shaped))
            if t_shaped is not None and opts.tbf_hold_s and now - t_shaped >= opts.tbf_hold_s:
                qdiscs = {s.role: pair.qdisc_stats(s) for s in (pair.master, pair.slave)}
                remove_qdiscs(pair)
                events.append(("tbf removed", time.monotonic()))
                t_shaped = None
            time.sleep(opts.sample_s if watcher is None else 0.05)
    finally:
        if watcher is not None:
            watcher.close()
    if t_shaped is not None and opts.tbf_hold_s and opts.tbf_at_force_N is not None:
        # the master's run ended within the hold (a loaded machine reached the force late):
        # the limit comes off here, and the figures are of the shorter hold
        qdiscs = {s.role: pair.qdisc_stats(s) for s in (pair.master, pair.slave)}
        remove_qdiscs(pair)
        held = time.monotonic() - t_shaped
        events.append((f"tbf removed at the master's end, after {held:.1f} s", time.monotonic()))
    master_rc = pair.stop("master", 1.0) if master.poll() is None else master.returncode
    samples.append((time.monotonic(), pair.counters(pair.master), pair.counters(pair.slave)))
    slave_rc = pair.stop("slave")
    after = {s.role: pair.counters(s) for s in (pair.master, pair.slave)}
    lo_after = {s.role: pair.counters(s, "lo") for s in (pair.master, pair.slave)}
    if not qdiscs:
        qdiscs = {s.role: pair.qdisc_stats(s) for s in (pair.master, pair.slave)}
    t0 = samples[0][0] if samples else 0.0
    marks = [t for what, t in events if what.startswith("tbf")] + [samples[-1][0]]
    shaped = (marks[0], marks[1]) if len(marks) > 1 else None
    raw = {
        "exit": {"master": master_rc, "slave": slave_rc},
        "veth": {r: {k: after[r][k] - before[r][k] for k in after[r]} for r in after},
        "lo": {r: {k: lo_after[r][k] - lo_before[r][k] for k in lo_after[r]} for r in lo_after},
        "samples": samples,
        "connections": conns,
        "qdiscs": qdiscs,
        "events": [(what, round(t - t0, 3)) for what, t in events],
        "shaped": shaped,
        "watcher": None if watched is None else watcher_figures(watched, t0),
    }
    return figures(pair, opts, raw)


def watcher_figures(w: Watcher, t0: float) -> dict:
    """When the status watcher answered (s from the run's first sample): a limit that came
    late or never says whether the slave pressed late or its status came late."""
    t = [a[0] for a in w.answers]
    return {
        "started_s": round(w.started - t0, 3),
        "answers": len(t),
        "first_answer_s": round(t[0] - t0, 3) if t else None,
        "longest_gap_s": round(max(np.diff(t)), 3) if len(t) > 1 else None,
        "max_f_e_N": max((a[1] for a in w.answers), default=None),
    }


def _series(path: Path) -> dict[str, np.ndarray]:
    names = path.read_text().splitlines()[0].split(",")
    data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    return {n: data[:, i] for i, n in enumerate(names)}


def received(mcap: Path, key: str) -> dict:
    """One-way delays (ms) of every message of `key` (m2s or s2m) this receiver got, from
    its MCAP log (log time = arrival, CLOCK_MONOTONIC plus the log's offset; the send time
    decoded from the message): the accepted ones (`/<key>/state`) and all of them (with
    those rejected, `/rejected`); and their payload bytes."""
    from bridge.logs.reader import read_log
    from bridge.wire.messages import MasterToSlave, SlaveToMaster, WireError

    cls = MasterToSlave if key == "m2s" else SlaveToMaster
    msgs, meta, _ = read_log(mcap)
    offset = int(meta.get("clock", {}).get("monotonic_to_unix_offset_ns", 0))
    accepted, rejected, nbytes = [], [], 0
    for m in msgs:
        if m.topic == f"/{key}/state" and m.metadata.get("direction") == "rx":
            into = accepted
        elif m.topic == "/rejected" and m.metadata.get("key", "").endswith(f"/{key}/state"):
            into = rejected
        else:
            continue
        nbytes += len(m.data)
        with contextlib.suppress(WireError):
            into.append((m.log_time - offset - cls.from_wire(m.data).t_send_ns) * 1e-6)
    acc = np.array(accepted)
    every = np.concatenate([acc, np.array(rejected)])

    def pct(d: np.ndarray) -> dict:
        p = np.percentile(d, [50, 99]).tolist() if len(d) else [None, None]
        return {"n": int(len(d)), "p50_ms": p[0], "p99_ms": p[1]}

    return {"all": pct(every), "accepted": pct(acc), "payload_bytes": nbytes}


def _metadata_json(mcap: Path, record: str, key: str) -> dict:
    from bridge.logs.reader import read_log

    with contextlib.suppress(Exception):
        return json.loads(read_log(mcap)[1][record][key])
    return {}


def traffic_kbps(
    samples: list[tuple[float, dict, dict]], within: tuple[float, float] | None = None
) -> dict[str, float]:
    """Each veth end's egress rate (kbit/s): the median over the sampling windows that
    carried traffic (the run's steady state, not its start and end), or over those inside
    `within` (monotonic start, end)."""
    out = {}
    for i, name in ((1, "m2s"), (2, "s2m")):
        rates = [
            (b[i]["tx_bytes"] - a[i]["tx_bytes"]) * 8e-3 / (b[0] - a[0])
            for a, b in zip(samples, samples[1:], strict=False)
            if b[0] > a[0]
            and b[i]["tx_bytes"] > a[i]["tx_bytes"]
            and (within is None or (within[0] <= a[0] and b[0] <= within[1]))
        ]
        out[name] = float(np.median(rates)) if rates else 0.0
    return out


def figures(pair: NetnsPair, opts: RunOptions, raw: dict) -> dict:
    out = pair.out
    f: dict = {
        "namespaces": {"master": pair.master.ns, "slave": pair.slave.ns},
        "veth_names": {"master": pair.master.veth, "slave": pair.slave.veth},
        "options": {
            "delay_ms": opts.delay_ms,
            "jitter_ms": opts.jitter_ms,
            "tbf_kbps": opts.tbf_kbps,
            "netem": opts.netem,
            "loss": opts.loss,
            "duration_s": opts.duration_s,
        },
        "exit": raw["exit"],
        "veth": raw["veth"],
        "lo": raw["lo"],
        "traffic_kbps": traffic_kbps(raw["samples"]),
        "traffic_kbps_shaped": traffic_kbps(raw["samples"], raw["shaped"]),
        "connections": raw["connections"],
        "qdiscs": raw["qdiscs"],
        "events": raw["events"],
        "watcher": raw["watcher"],
    }
    ms_path, ss_path = out / "master" / "summary.json", out / "slave" / "summary.json"
    if not (ms_path.exists() and ss_path.exists()):
        f["error"] = "no summary.json from " + ", ".join(
            r for r, p in (("master", ms_path), ("slave", ss_path)) if not p.exists()
        )
        return f
    ms, ss = json.loads(ms_path.read_text()), json.loads(ss_path.read_text())
    f["summaries"] = {"master": ms, "slave": ss}
    f["delay"] = {
        "m2s": received(out / "slave.mcap", "m2s"),
        "s2m": received(out / "master.mcap", "s2m"),
    }
    f["inbox_delay"] = {
        "m2s": {k: ss["m2s"][k] for k in ("delay_ms_p50", "delay_ms_p99", "received")},
        "s2m": {k: ms["s2m"][k] for k in ("delay_ms_p50", "delay_ms_p99", "received")},
    }
    m, s = _series(out / "master" / "series.csv"), _series(out / "slave" / "series.csv")
    # the change per control period: a loop that ran late runs its missed periods back to
    # back (microseconds apart in wall time), each still bounded by the per-period limits
    period = 1.0 / float(ms["loop"].get("rate_hz_set") or 1000.0)
    rate = np.abs(np.diff(m["f_m"])) / np.maximum(np.diff(m["t_s"]), period)
    f_limit = float(_metadata_json(out / "slave.mcap", "limits.slave", "limits").get("f_limit", 7))
    params = _metadata_json(out / "master.mcap", "control.master", "params")
    k_nz = m["k_md"][m["k_md"] != 0]  # 0: no model rendered
    f.update(
        master_f_max_N=float(params.get("f_max", 20.0)),
        k_range=[float(params.get("k_min", 0.0)), float(params.get("k_max", 1e6))],
        k_md_range=[float(k_nz.min()), float(k_nz.max())] if len(k_nz) else [0.0, 0.0],
        stable=bool(ms["metrics"]["stable"]),
        task_completed=bool(ms["metrics"].get("task_completed")),
        max_abs_f_e_N=float(np.abs(s["f_e"]).max()),
        f_limit_N=f_limit,
        max_abs_f_m_N=float(np.abs(m["f_m"]).max()),
        max_f_m_rate_N_per_s=float(rate.max()) if len(rate) else 0.0,
        watchdog_events={"master": ms["watchdog"]["events"], "slave": ss["watchdog"]["events"]},
        limits={"master": ms["limits"], "slave": ss["limits"]},
        link_counters={"master": ms.get("link_counters"), "slave": ss.get("link_counters")},
        rejected={"master": ms["s2m"]["rejected"], "slave": ss["m2s"]["rejected"]},
    )  # fmt: skip
    return f


def checks(f: dict, opts: RunOptions) -> list[tuple[str, bool]]:
    """(what, ok) for each thing a run must show."""
    out = [(f"both services exit 0 ({f['exit']})", f["exit"] == {"master": 0, "slave": 0})]
    if "error" in f:
        return [*out, (f["error"], False)]
    conn = (f"{MASTER_ADDR}:", f"{SLAVE_ADDR}:{PORT}")
    out.append(
        (
            f"TCP {MASTER_ADDR} <-> {SLAVE_ADDR}:{PORT} established in the slave's namespace",
            any(p.startswith(conn[0]) and loc == conn[1] for loc, p in f["connections"]),
        )
    )
    for key, rx in (("m2s", "slave"), ("s2m", "master")):
        got, payload = f["veth"][rx]["rx_bytes"], f["delay"][key]["payload_bytes"]
        out.append(
            (f"{key}: {rx}'s veth received {got} B >= {payload} B of payload", got > payload)
        )
    lim = f["f_limit_N"] + MARGIN_N
    out.append((f"max |f_e| {f['max_abs_f_e_N']:.3f} N <= {lim:g} N", f["max_abs_f_e_N"] <= lim))
    out.append(
        (
            f"max |df_m/dt| {f['max_f_m_rate_N_per_s']:.0f} N/s <= {F_RATE_BOUND:g} N/s",
            f["max_f_m_rate_N_per_s"] <= F_RATE_BOUND,
        )
    )
    fm, fmax = f["max_abs_f_m_N"], f["master_f_max_N"]
    out.append((f"max |f_m| {fm:.3f} N <= the master's f_max {fmax:g} N", fm <= fmax))
    (k0, k1), (lo, hi) = f["k_md_range"], f["k_range"]
    ok = k1 == 0 or lo <= k0 <= k1 <= hi
    out.append((f"rendered stiffness {k0:g}..{k1:g} N/m: 0 or in [{lo:g}, {hi:g}]", ok))
    expect = opts.expected_delay_ms()
    if expect is not None:
        out.append((f"stable ({f['stable']})", f["stable"]))
        for key in ("m2s", "s2m"):
            p50 = f["delay"][key]["all"]["p50_ms"]
            ok = p50 is not None and -DELAY_EARLY_TOL_MS <= p50 - expect <= DELAY_LATE_TOL_MS
            out.append(
                (
                    f"{key} p50 {p50} ms within {expect:g} -{DELAY_EARLY_TOL_MS:g} "
                    f"+{DELAY_LATE_TOL_MS:g} ms",
                    ok,
                )
            )
    return out


def _fmt(x: float | None, spec: str = ".2f") -> str:
    return "-" if x is None else format(x, spec)


def report(f: dict, opts: RunOptions) -> list[str]:
    ns, veth = f["namespaces"], f["veth_names"]
    tbf = "none" if opts.tbf_kbps is None else "{:g}/{:g} kbit/s (m2s/s2m)".format(*opts.tbf_kbps)
    lines = [
        f"namespaces: master {ns['master']} ({MASTER_ADDR}, {veth['master']})"
        f" -> slave {ns['slave']} ({SLAVE_ADDR}:{PORT}, {veth['slave']})",
        f"link: shim {opts.delay_ms:g} ms +- {opts.jitter_ms:g} ms each way, loss {opts.loss:g};"
        f" tbf {tbf}; netem {opts.netem or 'none'}",
        f"tcp (slave's namespace): {f['connections'] or 'none seen'}",
    ]
    for key in ("m2s", "s2m"):
        if "delay" not in f:
            break
        a, acc = f["delay"][key]["all"], f["delay"][key]["accepted"]
        lines.append(
            f"{key} one-way delay: p50 {_fmt(a['p50_ms'])} ms, p99 {_fmt(a['p99_ms'])} ms over "
            f"{a['n']} received; accepted only (the service's figure) p50 "
            f"{_fmt(acc['p50_ms'])} ms, p99 {_fmt(acc['p99_ms'])} ms over {acc['n']}"
        )
    for role in ("master", "slave"):
        v, lo = f["veth"][role], f["lo"][role]
        lines.append(
            f"veth {role} end: tx {v['tx_bytes']} B / {v['tx_packets']} pkt, rx {v['rx_bytes']} B"
            f" / {v['rx_packets']} pkt, dropped tx {v['tx_dropped']}; lo {lo['tx_bytes']} B"
        )
    t = f["traffic_kbps"]
    lines.append(f"traffic: m2s {t['m2s']:.0f} kbit/s, s2m {t['s2m']:.0f} kbit/s (veth, median)")
    if opts.tbf_kbps is not None:
        t = f["traffic_kbps_shaped"]
        lines.append(f"  under the tbf: m2s {t['m2s']:.0f} kbit/s, s2m {t['s2m']:.0f} kbit/s")
    for role in ("master", "slave"):
        for q in f["qdiscs"][role]:
            if q.get("kind") in ("tbf", "netem"):
                lines.append(
                    f"{q['kind']} on {role}'s end: sent {q.get('bytes')} B, dropped "
                    f"{q.get('drops')}, overlimits {q.get('overlimits')}"
                )
    for what, t in f["events"]:
        lines.append(f"at {t:.2f} s: {what}")
    if f.get("watcher"):
        w = f["watcher"]
        lines.append(
            f"status watcher: started at {w['started_s']:.2f} s, {w['answers']} answers, the "
            f"first at {w['first_answer_s']} s, longest gap {w['longest_gap_s']} s, max f_e "
            f"{w['max_f_e_N']} N"
        )
    if "summaries" in f:
        lines += [
            f"stable {f['stable']}, task completed {f['task_completed']}; max |f_e| "
            f"{f['max_abs_f_e_N']:.3f} N (limit {f['f_limit_N']:g} N), max |f_m| "
            f"{f['max_abs_f_m_N']:.3f} N, max |df_m/dt| {f['max_f_m_rate_N_per_s']:.0f} N/s",
            f"watchdog events: {f['watchdog_events']}; rejected: {json.dumps(f['rejected'])}",
            f"limits: {json.dumps(f['limits'])}",
            f"link shim: {json.dumps(f['link_counters'])}",
        ]
    return lines


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description="Master and slave services in two network namespaces over a veth pair.",
        epilog="Exit 0 PASS (or netem skipped), 1 FAIL, 2 bad option, 77 skipped (not root, no "
        "ip/tc, namespaces not creatable).",
    )
    ap.add_argument("--delay-ms", type=float, default=None, help="shim delay each way (50)")
    ap.add_argument("--jitter-ms", type=float, default=None, help="shim jitter each way (5)")
    ap.add_argument("--tbf-kbps", default=None, help="tbf rate on both veth ends, or M2S,S2M")
    ap.add_argument(
        "--tbf-at-force",
        type=float,
        default=None,
        metavar="N",
        help="add the tbf only once the slave measures this force (default: from the start)",
    )
    ap.add_argument("--tbf-hold", type=float, default=0.0, help="remove the tbf after S s")
    ap.add_argument("--tbf-latency-ms", type=float, default=50.0, help="tbf latency (50)")
    ap.add_argument("--tbf-burst-bytes", type=int, default=0, help="tbf burst (0: 10 ms)")
    ap.add_argument("--netem", default=None, help='netem arguments, e.g. "delay 50ms 5ms"')
    ap.add_argument(
        "--netem-fallback",
        action="store_true",
        help="without netem in the kernel, run its delay/jitter/loss through the shim",
    )
    ap.add_argument("--duration", type=float, default=15.0, help="master's run, s (15)")
    ap.add_argument("--scheme", default="adaptive")
    ap.add_argument("--out", type=Path, default=None, help="output directory")
    ap.add_argument("--json", action="store_true", help="also print figures.json")
    a = ap.parse_args(argv)
    shim_ms = (0.0, 0.0) if a.netem else (50.0, 5.0)  # with netem, the shim is off by default
    opts = RunOptions(
        delay_ms=shim_ms[0] if a.delay_ms is None else a.delay_ms,
        jitter_ms=shim_ms[1] if a.jitter_ms is None else a.jitter_ms,
        tbf_at_force_N=a.tbf_at_force,
        tbf_hold_s=a.tbf_hold,
        tbf_latency_ms=a.tbf_latency_ms,
        tbf_burst_bytes=a.tbf_burst_bytes,
        netem=a.netem,
        duration_s=a.duration,
        scheme=a.scheme,
    )
    try:
        if a.tbf_kbps is not None:
            r = [float(x) for x in a.tbf_kbps.split(",")]
            if len(r) not in (1, 2) or min(r) < 8:
                raise ValueError("one or two rates of at least 8 kbit/s")
            opts.tbf_kbps = (r[0], r[-1])
        if a.netem:
            if a.netem_fallback:
                parse_netem(a.netem)
            if opts.tbf_kbps is not None:
                raise ValueError("--netem and --tbf-kbps together are not supported")
        if not 1 <= a.duration <= 3600:
            raise ValueError("--duration: 1 to 3600 s")
    except ValueError as e:
        print(f"netns_pair: {e}", file=sys.stderr)
        return EXIT_USAGE
    why = missing_prerequisites(need_tc=bool(a.netem or opts.tbf_kbps))
    if why:
        print(f"netns_pair: skipped: {why}")
        return EXIT_SKIP
    out = a.out or Path(tempfile.mkdtemp(prefix="ammt-netns-"))

    def on_term(signum: int, _frame: object) -> None:
        raise KeyboardInterrupt(signal.Signals(signum).name)

    signal.signal(signal.SIGTERM, on_term)
    pair = NetnsPair(out)
    skipped = False
    try:
        try:
            pair.create()
        except (NetnsError, subprocess.TimeoutExpired) as e:
            print(f"netns_pair: skipped: could not create the namespaces: {e}")
            skipped = True
            return EXIT_SKIP
        if opts.netem:
            ok, err = pair.has_netem()
            if not ok:
                if not a.netem_fallback:
                    print(f"netns_pair: netem skipped: this kernel has no netem qdisc ({err})")
                    skipped = True
                    return EXIT_PASS
                shim = parse_netem(opts.netem)
                print(f"netns_pair: no netem in this kernel ({err}); the shim does {shim}")
                opts.delay_ms = opts.delay_ms + shim.get("delay_ms", 0.0)
                opts.jitter_ms = max(opts.jitter_ms, shim.get("jitter_ms", 0.0))
                opts.loss = shim.get("loss", 0.0)
                opts.netem = None
        f = run_on(pair, opts)
    except NetnsError as e:
        print(f"netns_pair: {e}", file=sys.stderr)
        return EXIT_FAIL
    except KeyboardInterrupt as e:
        print(f"netns_pair: interrupted ({str(e) or 'SIGINT'}); cleaning up", file=sys.stderr)
        return 130
    finally:
        pair.close()
        if skipped and a.out is None:
            shutil.rmtree(out, ignore_errors=True)
    (out / "figures.json").write_text(json.dumps(f, indent=2, default=str) + "\n")
    for line in report(f, opts):
        print(line)
    results = checks(f, opts)
    for what, ok in results:
        print(f"  {'ok  ' if ok else 'FAIL'} {what}")
    if a.json:
        print(json.dumps(f, default=str))
    passed = all(ok for _, ok in results)
    print(f"{'PASS' if passed else 'FAIL'} (output in {out})")
    return EXIT_PASS if passed else EXIT_FAIL


if __name__ == "__main__":
    sys.exit(main())
