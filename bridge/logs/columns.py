"""Columnar tick batches: many tick records in one MCAP message.

A tick record per control period was one MCAP message per period (4 000 a second on a
4 kHz master), and a message costs far more to log than its 150 bytes: the rows of a
batch are instead gathered (one tuple per tick, ~0.4 us) and written as one message, each
field a packed little-endian array:

    msgpack map {"version": 1, "rows": n, "columns": {name: bytes, ...}}
      int   -> n x int64        float -> n x float64
      bool  -> n x uint8 (0/1)  vec3  -> n x 3 float64 (x, y, z of each row in turn)

The field names, kinds and order are those of the record dataclass
(`bridge.logs.session.record_fields`); the channel's metadata says `layout` = "columns",
`layout_version` and `fields` ("t_ns:int64,p_m:3xfloat64,..."), and its jsonschema is
generated from the same fields (`bridge.logs.session.tick_batch_schema`). A batch's
`log_time` is its FIRST row's time, `publish_time` its last row's, `sequence` the index
of its first row in the channel (mod 2^32), so a gap between batches is visible.

The old layout (one msgpack array per record, no `layout` metadata) still reads:
`decode_message` takes either.
"""

from __future__ import annotations

import functools
import keyword
import struct
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from itertools import chain
from typing import Any

import msgpack
import numpy as np

LAYOUT = "columns"
LAYOUT_VERSION = 1
KIND_TYPES = {"int": "int64", "float": "float64", "bool": "uint8", "vec3": "3xfloat64"}
"""How each field kind is packed (the channel's `fields` metadata uses these names)."""
_DTYPE = {"int": "<i8", "float": "<f8", "bool": "u1", "vec3": "<f8"}

Fields = Sequence[tuple[str, str]]


class ColumnsError(ValueError):
    """A batch that does not decode to the channel's fields."""


def fields_spec(fields: Fields) -> str:
    """The `fields` channel metadata: "name:type,..." in record order."""
    return ",".join(f"{n}:{KIND_TYPES[k]}" for n, k in fields)


_STRUCT = {"int": "q", "float": "d", "bool": "?", "vec3": "ddd"}


def row_struct(fields: Fields) -> struct.Struct:
    """One row packed little-endian without padding, fields in order (vec3 as 3 float64)."""
    return struct.Struct("<" + "".join(_STRUCT[k] for _, k in fields))


def row_dtype(fields: Fields) -> np.dtype:
    """The numpy record type of `row_struct`'s bytes."""
    return _row_dtype(tuple(fields))


@functools.lru_cache(maxsize=32)
def _row_dtype(fields: tuple[tuple[str, str], ...]) -> np.dtype:
    return np.dtype(
        [(n, ("<f8", (3,)) if k == "vec3" else _DTYPE[k]) for n, k in fields], align=False
    )


def pack_source(fields: Fields, value: Callable[[str], str]) -> tuple[str, str]:
    """Source that packs one row (`row_struct`) with `_pack`, each field's value spelled
    `value(name)`: (statements binding the vec3 values, indented four spaces; the call).
    A log's tick batches generate their row adders from it
    (`bridge.logs.session.SessionLog.row_sink`), so a record and its values pack alike:
    one `struct.pack` call with every value spelled out (~0.5 us a row; packing columns
    with `array` after a `zip` of the rows takes about twice as long)."""
    pre, args = [], []
    for name, kind in fields:
        if not name.isidentifier() or keyword.iskeyword(name) or name.startswith("_"):
            raise ValueError(f"field name {name!r} is not a public identifier")
        if kind == "vec3":
            if value(name) != name:
                pre.append(f"    {name} = {value(name)}\n")
            args += [f"{name}[0]", f"{name}[1]", f"{name}[2]"]
        else:
            args.append(value(name))
    return "".join(pre), f"_pack({', '.join(args)})"


def encode_packed(fields: Fields, packed_rows: Sequence[bytes]) -> bytes:
    """One batch message from rows packed by `row_struct` (`pack_source`): the rows are
    transposed into columns by numpy (one strided copy per field)."""
    a = np.frombuffer(b"".join(packed_rows), dtype=row_dtype(fields))
    cols = {name: a[name].tobytes() for name, _ in fields}
    packed: bytes = msgpack.packb(
        {"version": LAYOUT_VERSION, "rows": len(a), "columns": cols}, use_bin_type=True
    )
    return packed


def encode_rows(fields: Fields, rows: Sequence[Sequence[Any]]) -> bytes:
    """One batch message from row tuples in `fields` order (`record.row()`)."""
    pack = row_struct(fields).pack
    vec = [k == "vec3" for _, k in fields]
    flat = [
        pack(*chain.from_iterable(v if w else (v,) for v, w in zip(row, vec, strict=True)))
        for row in rows
    ]
    return encode_packed(fields, flat)


def decode_batch(
    fields: Fields, data: bytes, defaults: Mapping[str, Any] | None = None
) -> dict[str, np.ndarray]:
    """A batch's columns as arrays: int64, float64, bool, and (n, 3) float64 for vec3.
    A column the batch lacks is filled with its value in `defaults` (a field added to the
    record after the log was written); `ColumnsError` when there is none, or the message
    does not match `fields` otherwise."""
    try:
        obj = msgpack.unpackb(data, raw=False)
        version, n, cols = obj["version"], obj["rows"], obj["columns"]
    except Exception as e:
        raise ColumnsError(f"not a tick batch ({type(e).__name__})") from None
    if version != LAYOUT_VERSION:
        raise ColumnsError(f"tick batch layout version {version}, this reader knows 1")
    out: dict[str, np.ndarray] = {}
    for name, kind in fields:
        raw = cols.get(name)
        width = 3 if kind == "vec3" else 1
        if raw is None:
            if defaults is None or name not in defaults:
                raise ColumnsError(f"tick batch has no column {name!r}")
            shape = (n, 3) if kind == "vec3" else (n,)
            out[name] = np.full(
                shape, defaults[name], dtype=bool if kind == "bool" else _DTYPE[kind]
            )
            continue
        a = np.frombuffer(raw, dtype=_DTYPE[kind])
        if a.size != n * width:
            raise ColumnsError(f"column {name!r}: {a.size} values for {n} rows")
        if kind == "vec3":
            a = a.reshape(n, 3)
        elif kind == "bool":
            a = a.astype(bool)
        out[name] = a.astype(a.dtype.newbyteorder("="), copy=False)
    return out


def decode_row_message(
    fields: Fields, data: bytes, defaults: Mapping[str, Any] | None = None
) -> dict[str, np.ndarray]:
    """One record of the old layout (a msgpack array) as columns of one row; trailing
    fields it lacks take their value in `defaults` (as in `decode_batch`)."""
    vals = msgpack.unpackb(data)
    if not isinstance(vals, list):
        raise ColumnsError(f"tick record is a {type(vals).__name__}, not an array")
    missing = [name for name, _ in fields[len(vals) :]]
    if defaults is not None and missing and all(m in defaults for m in missing):
        vals = vals + [defaults[m] for m in missing]
    if len(vals) != len(fields):
        raise ColumnsError(f"tick record of {len(vals)} values, expected {len(fields)}")
    return {
        name: np.array([v], dtype=_DTYPE[kind] if kind != "bool" else bool).reshape(
            (1, 3) if kind == "vec3" else (1,)
        )
        for (name, kind), v in zip(fields, vals, strict=True)
    }


def is_batch_channel(metadata: dict[str, str]) -> bool:
    """Whether a tick channel holds batches (else: one record per message, the old layout)."""
    return metadata.get("layout") == LAYOUT


def decode_message(
    fields: Fields,
    metadata: dict[str, str],
    data: bytes,
    defaults: Mapping[str, Any] | None = None,
) -> dict[str, np.ndarray]:
    """The columns of one tick message of either layout (by its channel's metadata);
    `defaults` as in `decode_batch`."""
    if is_batch_channel(metadata):
        return decode_batch(fields, data, defaults)
    return decode_row_message(fields, data, defaults)


def concat(fields: Fields, parts: Iterable[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Batches' columns joined, in the given order (empty arrays when there are none)."""
    parts = list(parts)
    out: dict[str, np.ndarray] = {}
    for name, kind in fields:
        if parts:
            out[name] = np.concatenate([p[name] for p in parts])
        else:
            shape = (0, 3) if kind == "vec3" else (0,)
            out[name] = np.empty(shape, dtype=_DTYPE[kind] if kind != "bool" else bool)
    return out


def rows(fields: Fields, cols: dict[str, np.ndarray]) -> Iterator[dict[str, Any]]:
    """Rows as dicts of plain Python values, as the old layout decoded: int, float
    (NaN kept), bool, and [x, y, z] lists for vec3."""
    names = [n for n, _ in fields]
    lists = [cols[n].tolist() for n in names]
    for vals in zip(*lists, strict=True):
        yield dict(zip(names, vals, strict=True))


def row_tuples(fields: Fields, cols: dict[str, np.ndarray]) -> Iterator[tuple[Any, ...]]:
    """Rows as tuples in field order (`record.row()`'s order)."""
    return zip(*(cols[n].tolist() for n, _ in fields), strict=True)
