"""`ammt replay`: republish a log on Zenoh with its timing, or re-simulate its controllers.

Republishing takes the wire channels a process *sent* (direction tx) or saw on the bus
(`ammt record`), and puts each message on ammt/<pair>/<key> at its recorded log_time
(scaled by --rate), sleeping and then spinning for sub-millisecond timing.

Re-simulation (`--resim`) rebuilds each role's controller from the log's metadata and feeds
it, tick by tick, the inputs it recorded (device or robot state, the message it took that
tick, looked up by incarnation and sequence in what it received); it compares what comes out
with what was recorded: the rendered force, model force and jump (master), the position
command, mode, stiffness and segment (slave), and the bytes of every message sent.
"""

from __future__ import annotations

import json
import math
import re
import time
from pathlib import Path

from bridge.control.master import MasterController
from bridge.control.params import ControlParams
from bridge.control.slave import SlaveController
from bridge.logs.reader import LogMessage, iter_ticks, read_log
from bridge.logs.session import KEY_SUFFIX, WIRE_TOPICS


def select(msgs: list[LogMessage], topics: list[str] | None = None, start_s: float = 0.0,
           end_s: float | None = None) -> list[LogMessage]:
    """The wire messages to republish: tx or bus channels, filtered by topic (a name or a
    regular expression) and by time offset from the first message."""
    wire = [m for m in msgs if m.topic in WIRE_TOPICS and
            m.metadata.get("direction") in ("tx", "bus")]
    if topics:
        pats = [re.compile(t) for t in topics]
        wire = [m for m in wire if any(p.fullmatch(m.topic) or p.fullmatch(m.topic.strip("/"))
                                       or p.search(m.topic) for p in pats)]
    if not wire:
        return []
    t0 = min(m.log_time for m in msgs if m.topic in WIRE_TOPICS)
    lo = t0 + int(start_s * 1e9)
    hi = t0 + int(end_s * 1e9) if end_s is not None else None
    wire = [m for m in wire if m.log_time >= lo and (hi is None or m.log_time <= hi)]
    wire.sort(key=lambda m: m.log_time)
    return wire


def republish(session, msgs: list[LogMessage], pair: str, rate: float = 1.0,
              loop: bool = False, stop=None, on_put=None) -> int:
    """Put each message on Zenoh at its recorded time / rate. Returns messages sent."""
    from bridge.net.transport import control_publisher

    if rate <= 0:
        raise ValueError(f"--rate must be > 0, got {rate}")
    pubs = {}
    for m in msgs:
        if m.topic not in pubs:
            pubs[m.topic] = control_publisher(session, f"ammt/{pair}/{KEY_SUFFIX[m.topic]}")
    sent = 0
    try:
        while True:
            t_log0 = msgs[0].log_time
            t_wall0 = time.monotonic_ns() + 2_000_000
            for m in msgs:
                if stop is not None and stop.is_set():
                    return sent
                due = t_wall0 + int((m.log_time - t_log0) / rate)
                sleep_ns = due - time.monotonic_ns() - 300_000
                if sleep_ns > 0:
                    time.sleep(sleep_ns * 1e-9)
                while time.monotonic_ns() < due:
                    pass
                pubs[m.topic].put(m.data)
                sent += 1
                if on_put is not None:
                    on_put(m, time.monotonic_ns())
            if not loop:
                return sent
    finally:
        for p in pubs.values():
            p.undeclare()


def _close(a: float, b: float) -> float:
    """|a - b|, with NaN equal to NaN (no jump recorded and none computed)."""
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return 0.0
    if isinstance(a, float) and math.isnan(a) or isinstance(b, float) and math.isnan(b):
        return math.inf
    return abs(float(a) - float(b))


def _vec_diff(a, b) -> float:
    return max(abs(float(x) - float(y)) for x, y in zip(a, b, strict=True))


class _Comparison:
    """The largest difference seen per signal, and the first non-zero one."""

    def __init__(self) -> None:
        self.diffs: dict[str, float] = {}
        self.first_mismatch: dict | None = None

    def note(self, name: str, d: float, t_ns: int) -> None:
        if d >= self.diffs.get(name, 0.0):
            self.diffs[name] = d
        if d != 0.0 and self.first_mismatch is None:
            self.first_mismatch = {"signal": name, "t_ns": t_ns, "diff": d}


def _params(meta: dict, role: str) -> tuple[ControlParams, float, int]:
    m = meta.get(f"control.{role}")
    if m is None:
        raise ValueError(f"the log has no control.{role} metadata: not an ammt log of a "
                         f"{role} (or written by an older version)")
    p = json.loads(m["params"])
    p["normal"] = tuple(p["normal"])
    return ControlParams(**p), float(m["dt"]), int(m["boot"])


def resim(path: str | Path) -> dict:
    """Re-run every controller in the log; per role, the largest difference per signal."""
    msgs, meta, complete = read_log(path)
    out: dict = {"file": str(path), "complete": complete, "roles": {}}
    received: dict[str, dict[tuple[int, int], LogMessage]] = {"master": {}, "slave": {}}
    sent: dict[str, dict[int, list[bytes]]] = {"master": {}, "slave": {}}
    for m in msgs:
        role = m.metadata.get("role")
        if m.topic in ("/m2s/state", "/s2m/state") and role in received:
            if m.metadata.get("direction") == "rx":
                msg = WIRE_TOPICS[m.topic].from_wire(m.data)
                received[role][(msg.boot, msg.seq)] = msg
            elif m.metadata.get("direction") == "tx":
                sent[role].setdefault(m.log_time, []).append(m.data)
    offset = int(meta.get("clock", {}).get("monotonic_to_unix_offset_ns", 0))
    for role, topic in (("master", "/master/tick"), ("slave", "/slave/tick")):
        ticks = list(iter_ticks(msgs, topic))
        if not ticks:
            continue
        params, dt, boot = _params(meta, role)
        cmp = _Comparison()
        note = cmp.note
        n_cmp = 0
        missing = 0

        if role == "master":
            ctrl = MasterController(params, dt, boot=boot)
            for tk in ticks:
                msg = None
                if tk["taken_seq"] >= 0:
                    msg = received["master"].get((tk["taken_boot"], tk["taken_seq"]))
                    missing += msg is None
                ctrl.step(tuple(tk["p_m"]), tuple(tk["v_m"]), msg)
                t = tk["t_ns"]
                note("f_m", _close(ctrl.f_m, tk["f_m"]), t)
                note("f_md", _close(ctrl.f_md, tk["f_md"]), t)
                note("jump", _close(math.nan if ctrl.jump is None else ctrl.jump, tk["jump"]), t)
                note("mode", float(int(ctrl.mode) != tk["mode"]), t)
                for data in sent["master"].get(t + offset, []):
                    note("m2s bytes", float(ctrl.message(t).to_wire() != data), t)
                n_cmp += 1
        else:
            ctrl = SlaveController(params, dt, boot=boot)
            for tk in ticks:
                msg = None
                if tk["taken_seq"] >= 0:
                    msg = received["slave"].get((tk["taken_boot"], tk["taken_seq"]))
                    missing += msg is None
                p_s, t = tuple(tk["p_s"]), tk["t_ns"]
                if tk["holding"]:
                    ctrl.observe(t, p_s, tk["f_e"])
                    x_sd = p_s
                else:
                    x_sd = ctrl.step(t, p_s, tk["f_e"], msg)
                note("x_sd", _vec_diff(x_sd, tk["x_sd"]), t)
                note("mode", float(int(ctrl.mode) != tk["mode"]), t)
                note("k", _close(ctrl.k, tk["k"]), t)
                note("segment", float(ctrl.segment != tk["segment"]), t)
                for data in sent["slave"].get(t + offset, []):
                    note("s2m bytes", float(ctrl.message(t).to_wire() != data), t)
                n_cmp += 1
        out["roles"][role] = {
            "ticks": n_cmp, "max_diff": cmp.diffs, "messages_not_in_log": missing,
            "identical": all(v == 0.0 for v in cmp.diffs.values()) and not missing,
            "first_mismatch": cmp.first_mismatch}
    if not out["roles"]:
        raise ValueError(f"{path}: no /master/tick or /slave/tick channel to re-simulate")
    out["identical"] = all(r["identical"] for r in out["roles"].values())
    return out


def format_resim(r: dict) -> str:
    lines = [f"{r['file']}: {'bit-identical' if r['identical'] else 'DIFFERS'}"
             + ("" if r["complete"] else " (log cut off; compared what it holds)")]
    for role, d in r["roles"].items():
        lines.append(f"  {role}: {d['ticks']} ticks re-run, "
                     f"{'identical' if d['identical'] else 'differs'}")
        for name, v in d["max_diff"].items():
            lines.append(f"    max |diff| {name:10s} {v:.3g}")
        if d["messages_not_in_log"]:
            lines.append(f"    {d['messages_not_in_log']} ticks took a message that is not "
                         "in the log (recorded after the cut-off?)")
        if d["first_mismatch"]:
            fm = d["first_mismatch"]
            lines.append(f"    first mismatch: {fm['signal']} at t = {fm['t_ns']} ns "
                         f"({fm['diff']:.3g})")
    return "\n".join(lines)

