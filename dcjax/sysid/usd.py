"""The Crazyflie micro-SD card deck's binary log, read into named channels (versions 1 and 2).

Our own reader, written from the format's description (docs/identify.md, "Log formats"):

1. a magic byte 0xBC, a u16 format version and a u16 count of event types;
2. per event type: a u16 id, a NUL-terminated name, a u16 variable count and that many
   NUL-terminated "name(t)" strings, t a `struct` type letter (f float32, I uint32, …);
3. records up to the last 4 bytes: a u16 event id, a timestamp (version 2: u64 µs; version 1:
   u32 ms), then the event's variables packed in order;
4. the last 4 bytes: the CRC32 (zlib) of everything before them.

All integers are little-endian. Every defect is a DcjaxError naming the file and the byte.
"""

from __future__ import annotations

import dataclasses
import struct
import zlib

import numpy as np

from dcjax.errors import DcjaxError

MAGIC = 0xBC
VERSIONS = {1: ("<u4", 1e-3), 2: ("<u8", 1e-6)}   # timestamp dtype, seconds per count
TYPES = {"b": "i1", "B": "u1", "h": "<i2", "H": "<u2", "i": "<i4", "I": "<u4", "q": "<i8",
         "Q": "<u8", "e": "<f2", "f": "<f4", "d": "<f8"}


@dataclasses.dataclass(frozen=True)
class EventType:
    """One event type of the header: its id, name and variables ("name", struct letter)."""

    id: int
    name: str
    variables: tuple


@dataclasses.dataclass(frozen=True)
class UsdLog:
    """A decoded micro-SD log: the format version, its event types, and per variable the
    timestamps (s, from the log's own clock) and values as recorded, in file order."""

    path: str
    version: int
    events: tuple
    times: dict          # variable name → (N,) s
    values: dict         # variable name → (N,) as logged (float64)


def _fail(path, offset, what):
    raise DcjaxError(f"micro-SD log {path!r}, byte {offset}: {what}")


def _string(path, data, offset):
    end = data.find(b"\0", offset)
    if end < 0:
        _fail(path, offset, "a name runs past the end of the file (truncated header)")
    try:
        return data[offset:end].decode("ascii"), end + 1
    except UnicodeDecodeError:
        _fail(path, offset, "a name is not ASCII (not a micro-SD log, or corrupted)")


def _unpack(path, fmt, data, offset):
    size = struct.calcsize(fmt)
    if offset + size > len(data):
        _fail(path, offset, f"the file ends inside the header (truncated): {len(data)} bytes")
    return struct.unpack_from(fmt, data, offset), offset + size


def _header(path, data):
    (magic, version, n_events), offset = _unpack(path, "<BHH", data, 0)
    if magic != MAGIC:
        _fail(path, 0, f"magic byte 0x{magic:02X}, expected 0x{MAGIC:02X}: not a micro-SD log")
    if version not in VERSIONS:
        _fail(path, 1, f"format version {version}; this reader takes {sorted(VERSIONS)}")
    events = []
    for _ in range(n_events):
        (event_id,), offset = _unpack(path, "<H", data, offset)
        name, offset = _string(path, data, offset)
        (n_vars,), offset = _unpack(path, "<H", data, offset)
        variables = []
        for _ in range(n_vars):
            spec, at = _string(path, data, offset)
            if not (spec.endswith(")") and "(" in spec and spec[-2] in TYPES):
                _fail(path, offset, f"variable {spec!r} is not 'name(t)' with t one of "
                                    f"{''.join(TYPES)}")
            variables.append((spec[:spec.index("(")], spec[-2]))
            offset = at
        events.append(EventType(event_id, name, tuple(variables)))
    return version, tuple(events), offset


def read_usd(path: str) -> UsdLog:
    """Decode a micro-SD log, checking its CRC first. Raises DcjaxError for a file that is
    missing, truncated, of another format or version, or whose CRC does not match."""
    try:
        with open(path, "rb") as f:
            data = f.read()
    except FileNotFoundError as exc:
        raise DcjaxError(f"micro-SD log {path!r} does not exist") from exc
    except OSError as exc:
        raise DcjaxError(f"micro-SD log {path!r} cannot be read: {exc}") from exc
    if len(data) < 9:
        _fail(path, 0, f"only {len(data)} bytes: too short for a header and a CRC (truncated)")
    stored = struct.unpack("<I", data[-4:])[0]
    body = data[:-4]
    if zlib.crc32(body) != stored:
        _fail(path, len(body), f"CRC32 mismatch (stored 0x{stored:08X}, computed "
                               f"0x{zlib.crc32(body):08X}): the file is corrupted or truncated")
    version, events, offset = _header(path, body)
    ts_dtype, ts_scale = VERSIONS[version]
    by_id = {e.id: e for e in events}
    layouts = {e.id: np.dtype([("event", "<u2"), ("time", ts_dtype)]
                              + [(name, TYPES[t]) for name, t in e.variables])
               for e in events}
    chunks = {e.id: [] for e in events}
    if len(by_id) == 1:                      # one event type: fixed-size records, one read
        (only,) = by_id
        layout = layouts[only]
        n, rest = divmod(len(body) - offset, layout.itemsize)
        if rest:
            _fail(path, offset + n * layout.itemsize,
                  f"{rest} bytes after the last whole record (truncated record)")
        records = np.frombuffer(body, layout, count=n, offset=offset)
        wrong = np.nonzero(records["event"] != only)[0]
        if wrong.size:
            _fail(path, offset + int(wrong[0]) * layout.itemsize,
                  f"event id {int(records['event'][wrong[0]])} is not in the header")
        chunks[only].append(records)
    else:
        while offset < len(body):
            (event_id,), _ = _unpack(path, "<H", body, offset)
            if event_id not in layouts:
                _fail(path, offset, f"event id {event_id} is not in the header")
            layout = layouts[event_id]
            if offset + layout.itemsize > len(body):
                _fail(path, offset, "the file ends inside a record (truncated record)")
            chunks[event_id].append(np.frombuffer(body, layout, count=1, offset=offset))
            offset += layout.itemsize
    times, values = {}, {}
    for e in events:
        records = np.concatenate(chunks[e.id]) if chunks[e.id] else np.zeros(0, layouts[e.id])
        t = records["time"].astype(np.float64) * ts_scale
        for name, _ in e.variables:
            times[name] = t
            values[name] = records[name].astype(np.float64)
    return UsdLog(path=path, version=version, events=events, times=times, values=values)
