"""PX4 ULog files, through `pyulog` (the optional `.[logs]` extra), read into topics.

Each logged topic instance becomes one entry: its time stamps (s from the log's start) and its
fields as float arrays. Frames are converted where a FlightLog is built
(`dcjax.sysid.flightlog`): PX4's body frame is FRD and its world frame NED, dcjax's are FLU and
a z-up world (docs/identify.md, "Log formats").
"""

from __future__ import annotations

import os

import numpy as np

from dcjax.errors import DcjaxError

INSTALL = "reading PX4 ULog files needs pyulog: pip install -e '.[logs]'"
# The topics each input is read from, preferred first, and the field holding it.
TOPICS = {
    "gyro": (("vehicle_angular_velocity", "xyz"), ("sensor_combined", "gyro_rad")),
    "acc": (("vehicle_acceleration", "xyz"), ("sensor_combined", "accelerometer_m_s2")),
    "motors": (("actuator_motors", "control"), ("actuator_outputs", "output")),
    "vbat": (("battery_status", "voltage_v"),),
    "quat": (("vehicle_attitude", "q"),),
    "pos": (("vehicle_local_position", "x"),),
}


def source(topics: dict, key: str):
    """(topic, field) of the first of TOPICS[key] this log has, or None."""
    return next(((t, f) for t, f in TOPICS[key] if t in topics
                 and any(k == f or k.startswith(f + "[") for k in topics[t][1])), None)


ULOG_HEADER_BYTES = 16        # magic (7), version (1), timestamp (8)


def cut_message(path: str) -> tuple[int, int] | None:
    """Where a ULog file ends inside a message, (the message's offset, the bytes it lacks), or
    None when its last message ends with the file. After the 16-byte header every message is
    (uint16 size, uint8 type, size bytes), so the chain of sizes must end exactly at the file's
    end; a file cut short (a log whose writing stopped, a partial copy) ends inside one."""
    with open(path, "rb") as f:
        data = f.read()
    offset = ULOG_HEADER_BYTES
    while offset + 3 <= len(data):
        size = int.from_bytes(data[offset:offset + 2], "little")
        if offset + 3 + size > len(data):
            return offset, offset + 3 + size - len(data)
        offset += 3 + size
    return (offset, 3 - (len(data) - offset)) if offset < len(data) else None


def read_ulog(path: str) -> tuple[float, dict]:
    """(duration s, {topic: (t (N,) s, {field: (N,)})}); a topic logged in several instances
    is named "topic[i]" for instance i > 0. Raises DcjaxError for a file pyulog cannot read, a
    file that ends inside a message (`cut_message`: it says where the topics' samples end), or
    when pyulog is not installed (naming the extra to install)."""
    try:
        from pyulog import ULog
    except ImportError as exc:
        raise DcjaxError(INSTALL) from exc
    try:
        ulog = ULog(path)
    except FileNotFoundError as exc:
        raise DcjaxError(f"ULog file {path!r} does not exist") from exc
    except Exception as exc:  # noqa: BLE001 - pyulog raises bare exceptions on bad files
        raise DcjaxError(f"ULog file {path!r} cannot be read: {exc}") from exc
    start = ulog.start_timestamp
    topics = {}
    for d in ulog.data_list:
        name = d.name if d.multi_id == 0 else f"{d.name}[{d.multi_id}]"
        t = (np.asarray(d.data["timestamp"], np.float64) - start) * 1e-6
        fields = {k: np.asarray(v, np.float64) for k, v in d.data.items() if k != "timestamp"}
        topics[name] = (t, fields)
    cut = cut_message(path)
    if cut is not None:
        ends = [t[-1] for t, _ in topics.values() if t.size]
        ends = float(np.median(ends)) if ends else 0.0
        raise DcjaxError(f"ULog file {path!r} ends early: it is cut inside a message at byte "
                         f"{cut[0]} of {os.path.getsize(path)} ({cut[1]} bytes missing); its "
                         f"topics' samples end at {ends:.2f} s (the median topic's last), a log "
                         f"whose writing stopped or a partial copy")
    return (ulog.last_timestamp - start) * 1e-6, topics


def rate_hz(t) -> float:
    """Mean sample rate of time stamps `t` (s); 0 for fewer than two."""
    t = np.asarray(t)
    return float((t.size - 1) / (t[-1] - t[0])) if t.size > 1 and t[-1] > t[0] else 0.0
