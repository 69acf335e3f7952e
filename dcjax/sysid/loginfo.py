"""What a flight log holds: its format, duration, channels with unit, rate and gaps, and what
`dcjax identify` can fit from it (`dcjax log info`)."""

from __future__ import annotations

import dataclasses
import os

import numpy as np

from dcjax.errors import DcjaxError, check_choice
from dcjax.sysid.flightlog import CHANNEL_WORDS, MIN_IDENTIFY_HZ, NANOBENCH, USD_DEFAULTS, too_slow
from dcjax.sysid.ulog import TOPICS as ULOG_TOPICS
from dcjax.sysid.ulog import rate_hz

FORMATS = ("nanobench", "crazyflie_usd", "px4_ulog")
# A step longer than this many median steps is a gap.
GAP_FACTOR = 2.0

# Units of the Crazyflie log variables the micro-SD deck writes (firmware log groups), by
# group and name; anything else is listed with an empty unit.
USD_UNITS = {"acc": "g", "gyro": "deg/s", "motor": "PWM (0-65535)", "pm.vbat": "V",
             "stateEstimate.x": "m", "stateEstimate.y": "m", "stateEstimate.z": "m",
             "stateEstimate.vx": "m/s", "stateEstimate.vy": "m/s", "stateEstimate.vz": "m/s",
             "stateEstimate.roll": "deg", "stateEstimate.pitch": "deg",
             "stateEstimate.yaw": "deg", "stateEstimate.qw": "", "stateEstimate.qx": "",
             "stateEstimate.qy": "", "stateEstimate.qz": "", "ctrltarget.x": "m",
             "ctrltarget.y": "m", "ctrltarget.z": "m", "ctrltarget.yaw": "deg"}
# NanoBench's CSV columns and their units (the Crazyflie client's log variables, resampled).
# Columns whose unit we know; any other is listed with an empty unit rather than a guess.
CSV_UNITS = {**{f"imu_gyro_{a}": "rad/s" for a in "xyz"}, **{f"imu_acc_{a}": "g" for a in "xyz"},
             **{f"motor_motor_m{i}": "PWM (0-65535)" for i in range(1, 5)},
             **{f"p{a}": "m" for a in "xyz"}, **{f"v{a}": "m/s" for a in "xyz"},
             **{f"sp_ctrltarget_{a}": "m" for a in "xyz"},
             **{f"est_stateEstimate_{a}": "m" for a in "xyz"},
             **{f"est_stateEstimate_v{a}": "m/s" for a in "xyz"},
             "pwr_pm_vbat": "V", "qw": "", "qx": "", "qy": "", "qz": ""}


@dataclasses.dataclass(frozen=True)
class Channel:
    """One logged channel: samples, mean rate, and the steps longer than GAP_FACTOR × median."""

    name: str
    unit: str
    samples: int
    rate_hz: float
    gaps: int
    longest_step_s: float


@dataclasses.dataclass(frozen=True)
class LogInfo:
    """A log's description: channels, and what identification can and cannot use."""

    path: str
    format: str
    duration_s: float
    channels: tuple
    identify: tuple      # sentences
    flight: tuple = ()   # sentences: which controller flew it, where its onboard streams drop out


def _channel(name, unit, t) -> Channel:
    t = np.asarray(t, np.float64)
    step = np.diff(t)
    if step.size == 0:
        return Channel(name, unit, int(t.size), 0.0, 0, 0.0)
    return Channel(name, unit, int(t.size), rate_hz(t),
                   int(np.sum(step > GAP_FACTOR * float(np.median(step)))), float(step.max()))


def guess_format(path: str) -> str:
    """The format of a file from its extension or first byte."""
    if path.endswith(".ulg"):
        return "px4_ulog"
    if path.endswith(".csv"):
        return "nanobench"
    try:
        with open(path, "rb") as f:
            first = f.read(1)
    except OSError as exc:
        raise DcjaxError(f"log {path!r} cannot be read: {exc}") from exc
    if first == b"\xbc":
        return "crazyflie_usd"
    raise DcjaxError(f"log {path!r}: cannot tell its format (not .ulg, .csv or a micro-SD log); "
                     f"pass --format, one of {list(FORMATS)}")


def _usd(path):
    from dcjax.sysid.usd import read_usd

    log = read_usd(path)
    channels = []
    for event in log.events:
        for name, _ in event.variables:
            group = name.split(".")[0]
            unit = USD_UNITS.get(name, USD_UNITS.get(group, ""))
            channels.append(_channel(name, unit, log.times[name]))
    t = next(iter(log.times.values()), np.zeros(0))
    return float(t[-1] - t[0]) if t.size else 0.0, channels


def _csv(path):
    from dcjax.sysid.flightlog import _column, _read_csv

    header, body = _read_csv(path)           # a cut last row is dropped with a warning
    if "t" not in header:
        raise DcjaxError(f"log {path!r} has no column 't': not a NanoBench CSV")
    if not body:
        raise DcjaxError(f"log {path!r} has a header but no rows")
    times = _column(path, header, body, "t")
    if not np.all(np.isfinite(times)):
        bad = np.flatnonzero(~np.isfinite(times))
        raise DcjaxError(f"log {path!r}: column 't' is empty or not a number at row(s) "
                         f"{', '.join(str(i + 2) for i in bad[:5])}")
    if np.any(np.diff(times) <= 0):
        bad = np.flatnonzero(np.diff(times) <= 0)
        raise DcjaxError(f"log {path!r}: column 't' must increase strictly; it does not at "
                         f"row(s) {', '.join(str(i + 3) for i in bad[:5])}")
    timing = _channel("", "", times)            # every column shares the time column's samples
    channels = [dataclasses.replace(timing, name=c, unit=CSV_UNITS.get(c, ""))
                for c in header if c != "t"]
    return ((times[-1] - times[0]) if len(times) > 1 else 0.0, channels,
            flight_notes(path, header, body))


def _ulog(path):
    from dcjax.sysid.ulog import read_ulog

    duration, topics = read_ulog(path)
    return duration, [_channel(name, "", t) for name, (t, _) in sorted(topics.items())]


# What identification needs, by FlightLog key in words (CHANNEL_WORDS); the channels that
# carry each come from the readers' own maps, so a format's names are written in one place.
NEEDS = {
    "crazyflie_usd": {CHANNEL_WORDS[k]: names[-1:] if k == "acc" else names[:1]
                      for k, names in USD_DEFAULTS.items()},
    "nanobench": {CHANNEL_WORDS[k]: NANOBENCH[k][-1:] if k == "acc" else NANOBENCH[k][:1]
                  for k in CHANNEL_WORDS},
    "px4_ulog": {CHANNEL_WORDS[k]: tuple(t for t, _ in topics)
                 for k, topics in ULOG_TOPICS.items()},
}


def identify_use(fmt: str, channels) -> tuple:
    """Sentences: which of identification's inputs the log has, at what rate, and what follows."""
    by_name = {c.name: c for c in channels}
    have = {}
    for what, names in NEEDS[fmt].items():
        found = [by_name[n] for n in names if n in by_name]
        have[what] = max(found, key=lambda c: c.rate_hz) if found else None
    out = []
    core = ("gyro", "accelerometer", "motor commands")
    missing = [w for w in core if have[w] is None]
    if missing:
        out.append(f"identify cannot run: no {', no '.join(missing)}")
    else:
        slow = [f"{w} {have[w].name} at {have[w].rate_hz:.3g} Hz" for w in core
                if too_slow(have[w].rate_hz)]
        if slow:
            out.append(f"identify refuses it: {'; '.join(slow)}, below {MIN_IDENTIFY_HZ:g} Hz"
                       + (" (log with the system-identification bit of SDLOG_PROFILE)"
                          if fmt == "px4_ulog" else ""))
        else:
            rates = ", ".join(f"{w} {have[w].rate_hz:.4g} Hz" for w in core)
            out.append(f"identify can fit mixer_delay, motor_gain and thrust_scale from {rates}")
    if have["battery voltage"] is None:
        out.append("no battery voltage: the thrust scale is fitted without voltage "
                   "compensation")
    if have["position"] is None or have["attitude"] is None:
        out.append("no position or attitude: flapping_moment cannot be fitted, and there is "
                   "no pose to hold a simulation against")
    return tuple(out)


def flight_notes(path: str, header: list, body: list) -> tuple:
    """Sentences on a NanoBench flight (its CSV header and rows): the firmware controller its
    log shows (`replaylog.logged_controller`) and where its onboard streams drop out
    (`flightlog.csv_dropout`), from the columns it has."""
    from dcjax.sysid.flightlog import _column, csv_dropout
    from dcjax.sysid.replaylog import COMMANDS, CONTROLLER_WORDS, logged_controller

    if "t" not in header or len(body) < 3:
        return ()
    col = lambda names: np.stack([_column(path, header, body, c) for c in names], -1)  # noqa: E731
    t = _column(path, header, body, "t")
    t = t - t[0]
    imu_and_motors = ("gyro", "acc", "motors")
    dropout = (csv_dropout(path, header, body, t, *(col(NANOBENCH[k]) for k in imu_and_motors))
               if all(c in header for k in imu_and_motors for c in NANOBENCH[k]) else None)
    out = []
    if dropout is not None:
        out.append(f"its onboard streams drop out at {dropout:.2f} s (from there on they lie on a "
                   f"straight line in time: filled in, not logged); identify and replay use "
                   f"the rows before it")
    if all(c in header for c in COMMANDS + NANOBENCH["motors"]):
        usable = t < dropout if dropout is not None else np.ones(t.shape, bool)
        shown = logged_controller(col(COMMANDS), np.all(col(NANOBENCH["motors"]) > 0, 1)
                                  & usable)
        out.append(f"flown by {CONTROLLER_WORDS[shown]}: replay it with controller = "
                   f"\"{shown}\" (or \"from_log\")")
    return tuple(out)


def log_info(path: str, fmt: str | None = None) -> LogInfo:
    """Describe a log (format guessed from the file when `fmt` is None)."""
    if not os.path.exists(path):
        raise DcjaxError(f"log {path!r} does not exist")
    fmt = check_choice("format", fmt, FORMATS) if fmt else guess_format(path)
    duration, channels, *notes = {"crazyflie_usd": _usd, "nanobench": _csv,
                                  "px4_ulog": _ulog}[fmt](path)
    return LogInfo(path=path, format=fmt, duration_s=duration, channels=tuple(channels),
                   identify=identify_use(fmt, channels), flight=notes[0] if notes else ())


def format_info(info: LogInfo) -> str:
    """The text `dcjax log info` prints."""
    width = max((len(c.name) for c in info.channels), default=7)
    lines = [f"{info.path}: {info.format}, {info.duration_s:.1f} s, "
             f"{len(info.channels)} channels",
             f"  {'channel':<{width}}  {'unit':<14} {'samples':>8} {'rate (Hz)':>10} "
             f"{'gaps':>5} {'longest step (ms)':>18}"]
    for c in info.channels:
        lines.append(f"  {c.name:<{width}}  {c.unit:<14} {c.samples:>8} {c.rate_hz:>10.4g} "
                     f"{c.gaps:>5} {c.longest_step_s * 1e3:>18.3g}")
    lines += [f"  {s}" for s in info.identify + info.flight]
    return "\n".join(lines)
