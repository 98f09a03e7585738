"""Latency of the services' transport, the link shim's accuracy, and master loop timing.

1. One-way latency (half the round trip) on 127.0.0.1 between this process and a child:
   raw zenoh-python (64-byte payload, default publisher, echo in the subscriber callback)
   against the services' path (MasterToSlave.to_wire, express REAL_TIME DROP publisher
   behind a pass-through ShimPump, Inbox decode and validation, echo back the same way).
   Round trips alternate (one raw, one services) so machine noise hits both alike.
2. The shim's error: a ShimPump set to 50 ms, 1 kHz of messages; error = time published -
   (time submitted + 50 ms), p50 and p99.
3. Master loop lateness at 1 kHz and 4 kHz: PeriodicLoop running the master's real per-tick
   work (simulated device poll, MasterController.step, message encoding), p50/p99/max.

Targets (issue 3): latency ratio <= 1.3 at p50; shim error p99 <= 0.5 ms; 1 kHz loop
lateness p99 <= 100 us on an idle machine.

    python benchmarks/latency.py [--messages 3000] [--loop-seconds 5]
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import threading
import time

import numpy as np
import zenoh
from master_work import run_master_loop

from bridge.app.demo import free_port
from bridge.net.inbox import Inbox
from bridge.net.transport import ShimPump, TransportConfig, control_publisher, open_session
from bridge.wire.auth import Authenticator
from bridge.wire.link import LinkSettings
from bridge.wire.messages import MasterToSlave

BENCH_KEY = bytes(range(32))
"""A fixed key for the authenticated path (the benchmark's own, never a pair's)."""


def pong(endpoint: str) -> None:
    """Child: echo raw/ping -> raw/pong (as bytes) and svc/ping -> svc/pong (decoded,
    validated, re-encoded, through a ShimPump)."""
    s = open_session(TransportConfig(pair="bench", listen=(endpoint,)))
    raw_out = s.declare_publisher("bench/raw/pong")
    svc_pub = control_publisher(s, "bench/svc/pong")
    pump = ShimPump(svc_pub.put, LinkSettings())
    inbox: Inbox[MasterToSlave] = Inbox(MasterToSlave, "ping")
    inbox.listeners.append(lambda m, t: pump.submit(m.to_wire()))
    s.declare_subscriber("bench/raw/ping", lambda smp: raw_out.put(smp.payload.to_bytes()))
    s.declare_subscriber("bench/svc/ping", inbox.on_sample)
    mac_pump = ShimPump(control_publisher(s, "bench/mac/pong").put, LinkSettings())
    sign = Authenticator(BENCH_KEY, "bench", "s2m").sign
    mac_in: Inbox[MasterToSlave] = Inbox(
        MasterToSlave, "mac-ping", auth=Authenticator(BENCH_KEY, "bench", "m2s")
    )
    mac_in.listeners.append(lambda m, t: mac_pump.submit(sign(m.to_wire())))
    s.declare_subscriber("bench/mac/ping", mac_in.on_sample)
    print("ready", flush=True)
    sys.stdin.readline()  # parent closes stdin to stop us
    pump.close()
    mac_pump.close()
    s.close()


def ping_both(
    s: zenoh.Session, n: int, period_s: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Alternate one raw, one services and one authenticated services round trip, n times
    each, so all see the same machine noise; returns one-way latencies (half the round
    trip) in us."""
    got = threading.Event()
    raw: list[int] = []
    svc: list[int] = []
    t_sent = [0]
    raw_pub = s.declare_publisher("bench/raw/ping")

    def on_raw(smp):
        raw.append(time.monotonic_ns() - t_sent[0])
        got.set()

    pump = ShimPump(control_publisher(s, "bench/svc/ping").put, LinkSettings())
    inbox: Inbox[MasterToSlave] = Inbox(MasterToSlave, "pong")

    def on_svc(m, t):
        svc.append(t - m.t_send_ns)
        got.set()

    inbox.listeners.append(on_svc)
    mac: list[int] = []
    mac_pump = ShimPump(control_publisher(s, "bench/mac/ping").put, LinkSettings())
    sign = Authenticator(BENCH_KEY, "bench", "m2s").sign
    mac_in: Inbox[MasterToSlave] = Inbox(
        MasterToSlave, "mac-pong", auth=Authenticator(BENCH_KEY, "bench", "s2m")
    )

    def on_mac(m, t):
        mac.append(t - m.t_send_ns)
        got.set()

    mac_in.listeners.append(on_mac)
    subs = [
        s.declare_subscriber("bench/raw/pong", on_raw),
        s.declare_subscriber("bench/svc/pong", inbox.on_sample),
        s.declare_subscriber("bench/mac/pong", mac_in.on_sample),
    ]
    time.sleep(0.5)
    payload = bytes(64)
    for i in range(n):
        got.clear()
        t_sent[0] = time.monotonic_ns()
        raw_pub.put(payload)
        got.wait(0.5)
        time.sleep(period_s)
        got.clear()
        m = MasterToSlave(
            i + 1, time.monotonic_ns(), (0.01, 0.02, 0.03), (0.0, 0.0, -0.01), 1.5, True, 7
        )
        pump.submit(m.to_wire())
        got.wait(0.5)
        time.sleep(period_s)
        got.clear()
        m = MasterToSlave(
            i + 1, time.monotonic_ns(), (0.01, 0.02, 0.03), (0.0, 0.0, -0.01), 1.5, True, 7
        )
        mac_pump.submit(sign(m.to_wire()))
        got.wait(0.5)
        time.sleep(period_s)
    for sub in subs:
        sub.undeclare()
    pump.close()
    mac_pump.close()
    raw_pub.undeclare()
    return (
        np.array(raw, dtype=float) / 2e3,
        np.array(svc, dtype=float) / 2e3,
        np.array(mac, dtype=float) / 2e3,
    )


def mac_cost_us(n: int = 20000) -> tuple[float, float]:
    """Per message, in this process: sign + verify of an m2s payload, and encode + decode
    (with validation) of the same message, in us (best of 5)."""
    import timeit

    a = Authenticator(BENCH_KEY, "bench", "m2s")
    m = MasterToSlave(1, 1, (0.01, 0.02, 0.03), (0.0, 0.0, -0.01), 1.5, True, 7)
    data = m.to_wire()
    mac = min(timeit.repeat(lambda: a.verify(a.sign(data)), number=n, repeat=5)) / n * 1e6
    wire = (
        min(timeit.repeat(lambda: MasterToSlave.from_wire(m.to_wire()), number=n, repeat=5))
        / n
        * 1e6
    )
    return mac, wire


def shim_error(n: int, delay_ms: float = 50.0) -> np.ndarray:
    sent: dict[bytes, int] = {}
    err: list[int] = []
    delay_ns = int(delay_ms * 1e6)

    def put(payload: bytes) -> None:
        err.append(time.monotonic_ns() - sent[payload] - delay_ns)

    pump = ShimPump(put, LinkSettings(delay_ms=delay_ms))
    for i in range(n):
        key = i.to_bytes(8, "little")
        sent[key] = time.monotonic_ns()
        pump.submit(key)
        time.sleep(0.001)
    time.sleep(delay_ms * 1e-3 + 0.2)
    pump.close()
    return np.array(err, dtype=float) / 1e6  # ms


def loop_lateness(rate_hz: float, seconds: float) -> dict:
    return run_master_loop(rate_hz, seconds).stats()


def pct(a: np.ndarray) -> tuple[float, float]:
    return float(np.percentile(a, 50)), float(np.percentile(a, 99))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--messages", type=int, default=3000)
    ap.add_argument("--loop-seconds", type=float, default=5.0)
    ap.add_argument("--pong", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.pong:
        pong(args.pong)
        return
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    child = subprocess.Popen(
        [sys.executable, __file__, "--pong", endpoint],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    assert child.stdout.readline().strip() == "ready"
    s = open_session(TransportConfig(pair="bench", connect=(endpoint,)))
    try:
        raw_a, svc_a, mac_a = ping_both(s, args.messages, 0.0005)
    finally:
        s.close()
        child.stdin.close()
        child.wait(10)
    r50, r99 = pct(raw_a)
    s50, s99 = pct(svc_a)
    print(f"one-way latency, 127.0.0.1, {len(raw_a)} / {len(svc_a)} messages at ~1 kHz")
    print(f"  raw zenoh-python   p50 {r50:7.1f} us   p99 {r99:7.1f} us")
    print(f"  services transport p50 {s50:7.1f} us   p99 {s99:7.1f} us")
    print(
        f"  ratio services/raw p50 {s50 / r50:7.2f}      p99 {s99 / r99:7.2f}   (target p50 <= 1.3)"
    )
    a50, a99 = pct(mac_a)
    print(
        f"  services + MAC     p50 {a50:7.1f} us   p99 {a99:7.1f} us   "
        f"ratio to raw p50 {a50 / r50:.2f}, to services {a50 / s50:.2f}"
    )
    mac_us, wire_us = mac_cost_us()
    print(
        f"MAC per message (sign + verify, HMAC-SHA256/128): {mac_us:.2f} us; "
        f"encode + decode with validation: {wire_us:.2f} us"
    )
    e = shim_error(2000)
    e50, e99 = pct(e)
    print(
        f"link shim error at 50 ms (published - due), {len(e)} messages: "
        f"p50 {e50:.3f} ms  p99 {e99:.3f} ms  max {e.max():.3f} ms  (target p99 <= 0.5)"
    )
    for hz in (1000.0, 4000.0) if args.loop_seconds > 0 else ():
        st = loop_lateness(hz, args.loop_seconds)
        print(
            f"master loop at {hz:.0f} Hz for {args.loop_seconds:g} s: rate "
            f"{st['rate_hz']:.1f} Hz, lateness p50 {st['lateness_us_p50']:.1f} us, "
            f"p99 {st['lateness_us_p99']:.1f} us, max {st['lateness_us_max']:.0f} us, "
            f"overruns {st['overruns']}" + ("  (target p99 <= 100 us)" if hz == 1000 else "")
        )


if __name__ == "__main__":
    main()
