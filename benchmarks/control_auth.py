"""What sealing a status or link query with the pair key costs (`bridge.wire.control`).

1. The seals alone: one whole exchange (the tool seals a request, the service opens it and
   seals its reply, the tool opens the reply), microseconds each, for a status-sized reply.
2. Over Zenoh on 127.0.0.1: status queries to a `RoleEndpoints` of this process through a
   second session (a client, as `ammt status` is), with and without a key, alternating so
   that the machine's noise falls on both alike; the round trip's median and p99 and the
   keyed/unkeyed ratio of the medians.

    python benchmarks/control_auth.py [--exchanges 20000] [--queries 400]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from bridge.app.demo import free_port
from bridge.net.transport import (
    Keys,
    RoleEndpoints,
    ShimPump,
    TransportConfig,
    open_session,
    query_control,
)
from bridge.wire.control import ControlAuth
from bridge.wire.link import LinkSettings

STATUS = {"state": "running", "loop": {"p99_us": 31.2}, "counts": list(range(200))}


def seals(n: int) -> float:
    tool, service = ControlAuth(bytes(32), "bench"), ControlAuth(bytes(32), "bench")
    body = json.dumps(STATUS).encode()
    t0 = time.perf_counter()
    for _ in range(n):
        sealed, nonce = tool.request("status", b"", time.time_ns())
        req = service.open_request("status", sealed, time.time_ns())
        tool.open_reply("status", nonce, service.reply("status", req.nonce, body))
    return (time.perf_counter() - t0) / n * 1e6


def queries(n: int) -> dict[str, np.ndarray]:
    ep = f"tcp/127.0.0.1:{free_port()}"
    server = open_session(TransportConfig(pair="bench", listen=(ep,)))
    client = open_session(TransportConfig(pair="bench", mode="client", connect=(ep,)))
    keys = Keys("bench")
    auth = {"plain": None, "keyed": ControlAuth(bytes(32), "bench")}
    pumps, roles = [], {}
    try:
        for name, control in auth.items():
            pump = ShimPump(lambda _b: None, LinkSettings(), name=f"bench-{name}")
            pumps.append(pump)
            # two roles of one pair: one answers plain, the other sealed
            role = "master" if name == "plain" else "slave"
            r = RoleEndpoints(server, keys, role, lambda: STATUS, pump, control=control)
            r.declare(token=False)
            roles[name] = (r, keys.status(role))
        time.sleep(0.5)
        rtt: dict[str, list[float]] = {"plain": [], "keyed": []}
        for i in range(n + 20):
            for name in ("plain", "keyed") if i % 2 else ("keyed", "plain"):
                t0 = time.perf_counter()
                got = query_control(client, roles[name][1], "status", auth[name], timeout=2.0)
                dt = time.perf_counter() - t0
                assert got and got[0][1], (name, got)
                if i >= 20:  # after the warm-up
                    rtt[name].append(dt * 1e6)
        return {k: np.array(v) for k, v in rtt.items()}
    finally:
        for pump in pumps:
            pump.close()
        client.close()
        server.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--exchanges", type=int, default=20000)
    ap.add_argument("--queries", type=int, default=400)
    a = ap.parse_args()
    print(f"seals: {seals(a.exchanges):.1f} us per whole exchange (request and reply)")
    r = queries(a.queries)
    for name, v in r.items():
        print(
            f"status query round trip, {name}: p50 {np.median(v):.0f} us, "
            f"p99 {np.percentile(v, 99):.0f} us ({len(v)} queries)"
        )
    print(f"keyed / plain, p50: {np.median(r['keyed']) / np.median(r['plain']):.2f}")


if __name__ == "__main__":
    main()
