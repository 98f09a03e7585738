"""`ammt log info | recover | export`: inspect, salvage and convert ammt MCAP logs."""

from __future__ import annotations

import json
from collections import defaultdict
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import msgpack

from bridge.logs.columns import (
    ColumnsError,
    decode_batch,
    decode_message,
    is_batch_channel,
    row_tuples,
)
from bridge.logs.reader import NotMcapError, read_log, scan_log
from bridge.logs.session import TICK_DEFAULTS, TICKS, WIRE_TOPICS, clock_schema, tick_schema
from bridge.logs.writer import ChannelSpec, Recorder
from bridge.wire.messages import SCHEMA_VERSION, recorded_version


def _progress_bar(path: str | Path, desc: str, enabled: bool = True):
    """A tqdm bar over the file's bytes on stderr, shown after 2 s, off when stderr is not
    a terminal (or `enabled` is False)."""
    import sys

    from tqdm import tqdm

    return tqdm(
        total=Path(path).stat().st_size,
        desc=desc,
        unit="B",
        unit_scale=True,
        delay=2.0,
        file=sys.stderr,
        disable=not enabled or not sys.stderr.isatty(),
        leave=False,
    )


def info(path: str | Path) -> dict:
    """Channels, message counts, duration and rates, like `mcap info`. Raises
    `NotMcapError` for a file that is not MCAP."""
    s = scan_log(path)
    per: dict[tuple, list[int]] = defaultdict(list)
    rows: dict[tuple, list[tuple[int, int, int]]] = defaultdict(list)
    """Batched tick channels: (first row's time, last row's time, rows) per batch."""
    for rec in s.messages:
        ch = s.channels.get(rec.channel_id)
        if ch is None:
            continue
        md = ch.metadata
        key = (ch.topic, md.get("role", ""), md.get("direction", ""), md.get("kind", ""))
        per[key].append(rec.log_time)
        if ch.topic in TICKS and is_batch_channel(md):
            try:
                n = len(decode_batch(TICKS[ch.topic], rec.data, TICK_DEFAULTS[ch.topic])["t_ns"])
            except ColumnsError:
                n = 0
            rows[key].append((rec.log_time, rec.publish_time, n))
    times_all = [t for ts in per.values() for t in ts]
    t0 = min(times_all, default=0)
    t1 = max(times_all, default=0)
    for batches in rows.values():  # a batch's last row can be the log's last time
        t1 = max([t1] + [b[1] for b in batches])
    channels = []
    for key, times in sorted(per.items()):
        topic, role, direction, kind = key
        span = (max(times) - min(times)) * 1e-9
        c = {
            "topic": topic,
            "role": role,
            "direction": direction,
            **({"kind": kind} if kind else {}),
            "messages": len(times),
            "rate_hz": (len(times) - 1) / span if span > 0 else None,
        }
        if key in rows:  # a batched tick channel: its records (ticks) too
            b = rows[key]
            n_rows = sum(r[2] for r in b)
            span = (max(r[1] for r in b) - min(r[0] for r in b)) * 1e-9
            c["records"] = n_rows
            c["record_rate_hz"] = (n_rows - 1) / span if span > 0 else None
        channels.append(c)
    return {
        "file": str(path),
        "complete": s.complete,
        "truncated": s.truncated,
        "skipped_chunks": s.skipped_chunks,
        "messages": len(times_all),
        "duration_s": (t1 - t0) * 1e-9,
        "start_ns": t0,
        "end_ns": t1,
        "channels": channels,
        "metadata": sorted(dict(s.metadata)),
    }


def format_info(d: dict) -> str:
    if d["complete"]:
        state = "yes"
    else:
        why = []
        if d.get("skipped_chunks"):
            why.append(f"{d['skipped_chunks']} corrupt chunk(s) skipped")
        if d.get("truncated") or not why:
            why.append("cut off")
        state = f"NO ({', '.join(why)}: use ammt log recover)"
    lines = [
        f"file:      {d['file']}",
        f"complete:  {state}",
        f"messages:  {d['messages']}",
        f"duration:  {d['duration_s']:.3f} s",
        f"metadata:  {', '.join(d['metadata'])}",
        "channels:",
    ]
    for c in d["channels"]:
        rate = f"{c['rate_hz']:9.1f} Hz" if c["rate_hz"] else "        -   "
        extra = f" [{c['kind']}]" if c.get("kind") else ""
        if "records" in c:
            r = c["record_rate_hz"]
            extra += f" = {c['records']} ticks" + (f" at {r:.1f} Hz" if r else "")
        lines.append(
            f"  {c['topic']:18s} {c['role']:7s} {c['direction']:6s} "
            f"{c['messages']:9d} msgs {rate}{extra}"
        )
    return "\n".join(lines)


class RecoverError(ValueError):
    """Recovery refused: the input is not MCAP, or the output would overwrite it."""


def same_file(a: str | Path, b: str | Path) -> bool:
    """Whether two paths name one file (symlinks, hard links, `./x` and `x`)."""
    pa, pb = Path(a), Path(b)
    if pa.resolve() == pb.resolve():
        return True
    try:
        return pa.exists() and pb.exists() and pa.samefile(pb)
    except OSError:
        return False


def recover(path: str | Path, out: str | Path, progress: bool = True) -> dict:
    """Copy everything readable from a cut-off or damaged log into a valid new file:
    records up to a cut-off tail, and around a corrupt chunk (skipped, counted in
    `skipped_chunks`). Raises `RecoverError` (nothing written) when the input is not an
    MCAP file or `out` is the input."""
    from mcap.writer import Writer

    if same_file(path, out):
        raise RecoverError(f"-o {out} is the input file itself: refusing to overwrite it")
    try:
        with _progress_bar(path, "reading", progress) as bar:
            s = scan_log(path, progress=bar.update)
    except NotMcapError as e:
        raise RecoverError(str(e)) from None
    sid: dict[int, int] = {}
    cid: dict[int, int] = {}
    n_msgs = lost = 0
    tmp = Path(out).with_name(Path(out).name + ".part")
    try:
        with open(tmp, "wb") as fout:
            w = Writer(fout)
            w.start(profile="ammt", library="ammt log recover")
            for i, sc in s.schemas.items():
                sid[i] = w.register_schema(sc.name, sc.encoding, sc.data)
            for i, ch in s.channels.items():
                cid[i] = w.register_channel(
                    ch.topic, ch.message_encoding, sid.get(ch.schema_id, 0), dict(ch.metadata)
                )
            for name, md in s.metadata:
                w.add_metadata(name, md)
            for rec in s.messages:
                c = cid.get(rec.channel_id)
                if c is None:  # its channel record was lost with a corrupt chunk
                    lost += 1
                    continue
                w.add_message(c, rec.log_time, rec.data, rec.publish_time, rec.sequence)
                n_msgs += 1
            w.finish()
        tmp.replace(out)
    finally:
        tmp.unlink(missing_ok=True)
    return {
        "messages": n_msgs,
        "channels": len(s.channels),
        "truncated": s.truncated,
        "skipped_chunks": s.skipped_chunks,
        "skipped_bytes": s.skipped_bytes,
        "orphaned_messages": lost,
        "was_complete": s.complete,
    }


def _object_schema(title: str, fields) -> bytes:
    types = {
        "int": {"type": "integer"},
        "float": {"type": "number"},
        "bool": {"type": "boolean"},
        "vec3": {
            "type": "object",
            "properties": {
                "x": {"type": "number"},
                "y": {"type": "number"},
                "z": {"type": "number"},
            },
        },
    }
    return json.dumps(
        {"title": title, "type": "object", "properties": {n: types[k] for n, k in fields}}
    ).encode()


def _as_object(fields: Iterable[tuple[str, str]], values: Sequence[Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for (name, kind), v in zip(fields, values, strict=True):
        if kind == "vec3":
            out[name] = {"x": v[0], "y": v[1], "z": v[2]}
        elif isinstance(v, float) and v != v:
            out[name] = None  # JSON has no NaN
        else:
            out[name] = v
    return out


def export_foxglove(path: str | Path, out: str | Path) -> dict:
    """JSON channels (jsonschema objects with named fields) that Foxglove decodes and plots:
    every wire and tick channel, topics prefixed with role and direction
    (/master/tx/m2s/state, /master/tick, ...). Times are kept."""
    msgs, meta, complete = read_log(path)
    rec = Recorder(out, clock_offset_ns=0, threaded=False)
    for name, data in meta.items():
        rec.metadata(name, data)
    chans: dict[tuple, int] = {}
    counts: dict[str, int] = defaultdict(int)
    for m in msgs:
        if m.topic in WIRE_TOPICS:
            cls = WIRE_TOPICS[m.topic]
            values = msgpack.unpackb(m.data)
            version = recorded_version(values) or SCHEMA_VERSION
            fields = [("schema_version", "int"), ("tag", "int")] + [
                (n, k)
                for n, k, _, _ in cls.spec_of(version)  # an older log: its fields
            ]
            topic = f"/{m.metadata.get('role', 'bus')}/{m.metadata.get('direction', '')}{m.topic}"
            title = f"ammt.{cls.__name__}"
        elif m.topic in TICKS:  # one JSON message per tick, at the tick's own time
            fields = list(TICKS[m.topic])
            topic, title = m.topic, tick_schema(m.topic)[0]
            key = (topic, title)
            if key not in chans:
                chans[key] = rec.channel(
                    ChannelSpec(topic, title, _object_schema(title, fields), encoding="json")
                )
            cols = decode_message(fields, m.metadata, m.data, TICK_DEFAULTS[m.topic])
            t_ns = cols["t_ns"]
            if not len(t_ns):
                continue
            off = m.log_time - int(t_ns[0])  # the log's clock offset (0: simulator)
            ch = chans[key]
            for i, row in enumerate(row_tuples(fields, cols)):
                t = row[0] + off
                obj = _as_object(fields, row)
                rec.write(ch, t, json.dumps(obj).encode(), t, (m.sequence + i) & 0xFFFFFFFF)
            counts[topic] += len(t_ns)
            continue
        elif m.topic == "/clock":  # JSON already: kept as it is, per role
            topic = f"/{m.metadata.get('role', 'bus')}/clock"
            key = (topic, "clock")
            if key not in chans:
                name, schema = clock_schema()
                chans[key] = rec.channel(ChannelSpec(topic, name, schema, encoding="json"))
            rec.write(chans[key], m.log_time, m.data, m.publish_time, m.sequence)
            counts[topic] += 1
            continue
        else:
            continue
        key = (topic, title)
        if key not in chans:
            chans[key] = rec.channel(
                ChannelSpec(topic, title, _object_schema(title, fields), encoding="json")
            )
        obj = _as_object(fields, values)
        rec.write(chans[key], m.log_time, json.dumps(obj).encode(), m.publish_time, m.sequence)
        counts[topic] += 1
    rec.close()
    return {"channels": dict(counts), "source_complete": complete}
