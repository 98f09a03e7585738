"""Real network stacks: the master and the slave in two network namespaces joined by a veth
pair (`scripts/netns_pair.py`), so their Zenoh traffic crosses a link with its own
addresses, counters and qdiscs instead of loopback.

(a) 50 ms of shim delay each way with 5 ms of jitter: the one-way delays measured by the
receivers are 50 ms at the median both ways (1 ms early to 5 ms late), the run is stable,
and the traffic went over the veth (the TCP connection between the two veth addresses, the
veth's byte counters above the payload the receivers logged, nothing on the namespaces'
loopback).
(b) once the slave presses, a tbf on both veth ends at a third of the traffic measured in
(a), for 4 s: the slave's force stays under its command limit + 0.5 N (as in
test_outages.py), the handle's force within the master's limits, both exit 0, and the
backlog is dropped or treated as silence (tbf drops, "old" rejects, watchdog events).
(c) the same as (a) with the kernel's netem instead of the shim, where the kernel has netem.

Skipped, with the reason, when not root, without `ip`/`tc`, or when the namespaces cannot be
created. Both namespaces share one kernel, hence one CLOCK_MONOTONIC: the delays compare
send and arrival times directly."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[2]
DURATION_S = 15.0
DELAY_MS, JITTER_MS = 50.0, 5.0


def _load_script():
    spec = importlib.util.spec_from_file_location("netns_pair", ROOT / "scripts" / "netns_pair.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules["netns_pair"] = mod  # dataclasses look their module up
    spec.loader.exec_module(mod)
    return mod


nn = _load_script()


def skip(reason: str):
    print(f"SKIP: {reason}")
    pytest.skip(reason)


def namespaces() -> set[str]:
    p = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True, timeout=10)
    return {line.split()[0] for line in p.stdout.splitlines() if line.strip()}


@pytest.fixture(scope="module")
def netns(tmp_path_factory):
    """Makes `NetnsPair`s with their namespaces created; the finalizer closes every one
    (services, namespaces, veths, qdiscs) and checks that none of its namespaces is left."""
    why = nn.missing_prerequisites(need_tc=True)
    if why:
        skip(f"netns: {why}")
    made: list = []

    def make(name: str):
        pair = nn.NetnsPair(tmp_path_factory.mktemp(name))
        made.append(pair)
        try:
            pair.create()
        except (nn.NetnsError, subprocess.TimeoutExpired) as e:
            skip(f"netns: cannot create the namespaces: {e}")
        return pair

    yield make
    names = {ns for p in made for ns in (p.master.ns, p.slave.ns)}
    for p in made:
        p.close()
    assert not names & namespaces(), "namespaces left behind"


def run_pair(netns, name: str, **options) -> tuple[dict, object]:
    """One run in a fresh pair of namespaces: start the slave and the master, shape, wait
    for the master, stop the slave; the figures (printed) and the options. The pair is
    closed here and again, if anything failed, by the fixture's finalizer."""
    pair = netns(name)
    opts = nn.RunOptions(duration_s=DURATION_S, **options)
    try:
        f = nn.run_on(pair, opts)
    finally:
        pair.close()
    print(f"--- {name}")
    for line in nn.report(f, opts):
        print(line)
    return f, opts


def failed_checks(f: dict, opts) -> list[str]:
    results = nn.checks(f, opts)
    for what, ok in results:
        print(f"  {'ok  ' if ok else 'FAIL'} {what}")
    return [what for what, ok in results if not ok]


@pytest.fixture(scope="module")
def shim_run(netns):
    return run_pair(netns, "shim", delay_ms=DELAY_MS, jitter_ms=JITTER_MS)


def assert_delayed_run_over_the_veth(f: dict, opts, expect_ms: float) -> None:
    assert not failed_checks(f, opts)  # exits, TCP seen, counters, forces, stable, p50s
    assert f["exit"] == {"master": 0, "slave": 0}
    assert f["stable"]
    for key in ("m2s", "s2m"):
        d = f["delay"][key]["all"]
        assert d["n"] > 1000
        late = d["p50_ms"] - expect_ms
        assert -nn.DELAY_EARLY_TOL_MS <= late <= nn.DELAY_LATE_TOL_MS, (key, d)
        assert d["p99_ms"] > d["p50_ms"] + 5.0, (key, d)  # the jitter is there
        assert f["inbox_delay"][key]["delay_ms_p50"] is not None  # the service measured it
    # the TCP connection joins the two veth addresses, seen in the slave's namespace
    assert any(
        local == f"{nn.SLAVE_ADDR}:{nn.PORT}" and peer.startswith(f"{nn.MASTER_ADDR}:")
        for local, peer in f["connections"]
    ), f["connections"]
    v = f["veth"]
    # every byte the receivers logged came through the veth: its counters grew by more
    assert v["slave"]["rx_bytes"] > f["delay"]["m2s"]["payload_bytes"] > 100_000
    assert v["master"]["rx_bytes"] > f["delay"]["s2m"]["payload_bytes"] > 100_000
    # one link: what one end sent the other received (to within a last packet or two)
    assert abs(v["master"]["tx_bytes"] - v["slave"]["rx_bytes"]) < 0.01 * v["master"]["tx_bytes"]
    # and nothing went over either namespace's loopback
    for role in ("master", "slave"):
        assert f["lo"][role]["tx_bytes"] < 0.01 * v[role]["tx_bytes"], f["lo"]


def test_a_shim_delay_between_two_namespaces(shim_run):
    f, opts = shim_run
    assert_delayed_run_over_the_veth(f, opts, DELAY_MS)
    t = f["traffic_kbps"]
    print(f"pair traffic: m2s {t['m2s']:.0f} kbit/s, s2m {t['s2m']:.0f} kbit/s")
    assert t["m2s"] > 100 and t["s2m"] > 100


def test_b_a_kernel_rate_limit_below_the_traffic(netns, shim_run):
    base = shim_run[0]["traffic_kbps"]
    rates = (max(8.0, base["m2s"] / 3.0), max(8.0, base["s2m"] / 3.0))
    f, opts = run_pair(
        netns,
        "tbf",
        delay_ms=DELAY_MS,
        jitter_ms=JITTER_MS,
        tbf_kbps=rates,
        # the pair is pressing when the limit hits, early enough in the press that the 4 s
        # hold ends before the master does (at 2.5 N, reached 19 s in under load, the
        # master's run ended first)
        tbf_at_force_N=1.0,
        tbf_hold_s=4.0,
    )
    assert [what.split(" ")[:2] for what, _ in f["events"]] == [
        ["tbf", "added"],
        ["tbf", "removed"],
    ], (f["events"], f["watcher"])
    # safe: exits, the slave's force under its limit + 0.5 N, the handle's force, its rate
    # and the rendered stiffness within the master's limits
    assert not failed_checks(f, opts)
    assert f["exit"] == {"master": 0, "slave": 0}
    assert f["max_abs_f_e_N"] <= f["f_limit_N"] + nn.MARGIN_N
    assert f["max_f_m_rate_N_per_s"] <= nn.F_RATE_BOUND
    assert f["max_abs_f_m_N"] <= f["master_f_max_N"]
    # the limit bit: under it each direction carried well below the unlimited traffic
    shaped = f["traffic_kbps_shaped"]
    print(f"tbf {rates[0]:.0f}/{rates[1]:.0f} kbit/s; carried {shaped}; stable {f['stable']}")
    for key in ("m2s", "s2m"):
        assert 0 < shaped[key] < 0.6 * base[key], (key, shaped, base)
    # the backlog: the kernel dropped packets and the watchdogs fired. Whether a queue also
    # grew past the receivers' age bound (rejects "old") depends on how fast the pair sends
    # while the limit holds, which a loaded machine lowers: 0 in one of two busy runs
    drops = sum(q.get("drops", 0) for qs in f["qdiscs"].values() for q in qs)
    old = sum(r.get("old", 0) for r in f["rejected"].values())
    print(f"tbf drops {drops}, old rejects {old}, watchdog events {f['watchdog_events']}")
    assert drops > 0
    assert f["watchdog_events"]["master"] >= 1 and f["watchdog_events"]["slave"] >= 1


def test_c_kernel_netem_instead_of_the_shim(netns):
    probe = netns("netem-probe")
    ok, err = probe.has_netem()
    probe.close()
    if not ok:
        skip(f"netem: this kernel has no netem qdisc ({err}); the shim does delay and loss")
    f, opts = run_pair(
        netns, "netem", delay_ms=0.0, jitter_ms=0.0, netem=f"delay {DELAY_MS:g}ms {JITTER_MS:g}ms"
    )
    assert_delayed_run_over_the_veth(f, opts, DELAY_MS)
