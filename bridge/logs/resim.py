"""`ammt replay --resim`: re-run each role's station on the inputs its log recorded.

Re-simulation rebuilds each role's tick object (`bridge.control.station`) from the log's
metadata and feeds it, tick by tick, the inputs it recorded (device or robot state, the
watchdog's scale or the slave's hold, the message it took that tick, looked up by
incarnation and sequence in what it received); it compares what comes out with what was
recorded: every output field of the tick record, and the bytes of every message sent.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import msgpack

from bridge.control.limits import SafetyLimits
from bridge.control.params import ControlParams
from bridge.control.station import MasterStation, MasterTick, SlaveStation, SlaveTick
from bridge.logs.reader import iter_ticks, read_log
from bridge.logs.session import WIRE_TOPICS
from bridge.wire.messages import (
    SCHEMA_VERSION,
    MasterToSlave,
    SlaveToMaster,
    Vec3,
    WireMessage,
    recorded_version,
)

MASTER_OUTPUTS = ("f_m", "f_md", "jump", "mode", "k_md", "x_ref", "E_m")
SLAVE_OUTPUTS = ("x_sd", "mode", "k", "segment")
"""The fields of each tick record that the station computes (the rest are its inputs)."""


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
        self.first_mismatch: dict[str, Any] | None = None

    def note(self, name: str, d: float, t_ns: int) -> None:
        if d >= self.diffs.get(name, 0.0):
            self.diffs[name] = d
        if d != 0.0 and self.first_mismatch is None:
            self.first_mismatch = {"signal": name, "t_ns": t_ns, "diff": d}


def _params(meta: dict[str, dict[str, str]], role: str) -> tuple[ControlParams, float, int, int]:
    m = meta.get(f"control.{role}")
    if m is None:
        raise ValueError(
            f"the log has no control.{role} metadata: not an ammt log of a "
            f"{role} (or written by an older version)"
        )
    p = json.loads(m["params"])
    p["normal"] = tuple(p["normal"])
    return ControlParams(**p), float(m["dt"]), int(m["boot"]), int(m.get("send_every", 1))


def _limits(meta: dict, role: str) -> tuple[SafetyLimits, Vec3 | None] | None:
    """The receive-side limits a service ran with (metadata "limits.<role>"), if any."""
    m = meta.get(f"limits.{role}")
    if m is None:
        return None
    d = json.loads(m["limits"])
    d["box_lo"], d["box_hi"] = tuple(d["box_lo"]), tuple(d["box_hi"])
    p0 = json.loads(m["p0"])
    return SafetyLimits(**d), (tuple(p0) if p0 is not None else None)


def _diff(a: Any, b: Any) -> float:
    """a: a computed output, b: the value the log recorded (decoded msgpack)."""
    if isinstance(a, (tuple, list)):
        return _vec_diff(a, b)
    if isinstance(a, float) or isinstance(b, float):
        return _close(float(a), float(b))
    return float(a != b)


def _version(data: bytes) -> int:
    """The schema version a recorded wire message was written in (this one's if unreadable:
    the byte comparison then reports the difference)."""
    try:
        values = msgpack.unpackb(data)
    except Exception:  # msgpack raises several unrelated types
        return SCHEMA_VERSION
    v = recorded_version(values)
    return SCHEMA_VERSION if v is None else v


def resim(path: str | Path) -> dict[str, Any]:
    """Re-run every role's station in the log; per role, the largest difference per
    signal."""
    msgs, meta, complete = read_log(path)
    out: dict[str, Any] = {"file": str(path), "complete": complete, "roles": {}}
    received: dict[str, dict[tuple[int, int], tuple[WireMessage, int]]] = {
        "master": {},
        "slave": {},
    }
    offset = int(meta.get("clock", {}).get("monotonic_to_unix_offset_ns", 0))
    sent: dict[str, dict[int, list[bytes]]] = {"master": {}, "slave": {}}
    for m in msgs:
        role = m.metadata.get("role")
        if m.topic in ("/m2s/state", "/s2m/state") and role in received:
            if m.metadata.get("direction") == "rx":
                got = WIRE_TOPICS[m.topic].from_log(m.data)
                # the arrival time goes into the station's clock echo
                received[role][(got.boot, got.seq)] = (got, m.log_time - offset)
            elif m.metadata.get("direction") == "tx":
                sent[role].setdefault(m.log_time, []).append(m.data)
    for role, topic in (("master", "/master/tick"), ("slave", "/slave/tick")):
        ticks = list(iter_ticks(msgs, topic))
        if not ticks:
            continue
        params, dt, boot, send_every = _params(meta, role)
        cmp = _Comparison()
        note = cmp.note
        n_cmp = 0
        missing = 0
        st: MasterStation | SlaveStation
        outputs: tuple[str, ...]
        limits = _limits(meta, role)
        if role == "master":
            st = MasterStation(params, dt, boot=boot, send_every=send_every)
            outputs, wire = MASTER_OUTPUTS, "m2s bytes"
            if limits is not None:
                st.ctrl.set_limits(limits[0])
        else:
            st = SlaveStation(params, dt, boot=boot, send_every=send_every)
            outputs, wire = SLAVE_OUTPUTS, "s2m bytes"
            if limits is not None and limits[1] is not None:
                st.ctrl.set_limits(limits[0], limits[1])
        # an older log's messages are compared in its own schema version
        first = next(iter(sent[role].values()), None)
        version = _version(first[0]) if first else SCHEMA_VERSION
        for tk in ticks:
            msg = None
            arrival: int | None = None
            if tk["taken_seq"] >= 0:
                entry = received[role].get((tk["taken_boot"], tk["taken_seq"]))
                missing += entry is None
                if entry is not None:
                    msg, arrival = entry
            t = tk["t_ns"]
            rec: MasterTick | SlaveTick
            if isinstance(st, MasterStation):
                assert msg is None or isinstance(msg, SlaveToMaster)  # the master took s2m
                rec = st.tick(
                    t,
                    tuple(tk["p_m"]),
                    tuple(tk["v_m"]),
                    msg,
                    tk["scale"],
                    tk["phase"],
                    tk["window"],
                    arrival_ns=arrival,
                )
            else:
                assert msg is None or isinstance(msg, MasterToSlave)  # the slave took m2s
                rec = st.tick(
                    t,
                    tuple(tk["p_s"]),
                    tk["f_e"],
                    msg,
                    master_silent=tk["holding"],
                    f_e_true=tk["f_e_true"],
                    arrival_ns=arrival,
                    fresh=tk["fresh"],  # True in logs older than the field
                )
            for name in outputs:
                note(name, _diff(getattr(rec, name), tk[name]), t)
            recorded = sent[role].get(t + offset, [])
            mine = [st.sent.to_wire_as(version)] if st.sent is not None else []
            if recorded or mine:
                note(wire, float(mine != recorded), t)
            n_cmp += 1
        out["roles"][role] = {
            "ticks": n_cmp,
            "max_diff": cmp.diffs,
            "messages_not_in_log": missing,
            "identical": all(v == 0.0 for v in cmp.diffs.values()) and not missing,
            "first_mismatch": cmp.first_mismatch,
        }
    if not out["roles"]:
        raise ValueError(f"{path}: no /master/tick or /slave/tick channel to re-simulate")
    out["identical"] = all(r["identical"] for r in out["roles"].values())
    return out


def format_resim(r: dict[str, Any]) -> str:
    lines = [
        f"{r['file']}: {'bit-identical' if r['identical'] else 'DIFFERS'}"
        + ("" if r["complete"] else " (log cut off; compared what it holds)")
    ]
    for role, d in r["roles"].items():
        lines.append(
            f"  {role}: {d['ticks']} ticks re-run, {'identical' if d['identical'] else 'differs'}"
        )
        for name, v in d["max_diff"].items():
            lines.append(f"    max |diff| {name:10s} {v:.3g}")
        if d["messages_not_in_log"]:
            lines.append(
                f"    {d['messages_not_in_log']} ticks took a message that is not "
                "in the log (recorded after the cut-off?)"
            )
        if d["first_mismatch"]:
            fm = d["first_mismatch"]
            lines.append(
                f"    first mismatch: {fm['signal']} at t = {fm['t_ns']} ns ({fm['diff']:.3g})"
            )
    return "\n".join(lines)
