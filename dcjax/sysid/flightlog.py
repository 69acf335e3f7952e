"""Flight logs at the boundary: a CSV log read into SI units, validated row by row.

What `dcjax identify` reads a vehicle's actuation delay and motor lag from: it maps a log's
columns to what the model needs — time, body rates, body specific force, per-motor commands,
battery voltage, attitude and position — in SI units, and refuses a log it cannot trust,
naming the file, the column and the rows. A row is never skipped silently.

Formats: `"nanobench"` (NanoBench's Crazyflie 2.1 logs: accelerometer in g, Vicon quaternion
scalar-last, PWM commands 0-65535), a `columns` table of the same keys for other CSV logs,
`"crazyflie_usd"` (the Crazyflie micro-SD deck's binary log, `dcjax.sysid.usd`) and
`"px4_ulog"` (PX4 ULog through pyulog, `dcjax.sysid.ulog`). The battery voltage, attitude and
position are optional: a log of the IMU and the motor commands alone is a FlightLog too.
"""

from __future__ import annotations

import csv
import dataclasses
import warnings

import numpy as np

from dcjax.errors import DcjaxError, check_keys
from dcjax.model.vehicle import GRAVITY

# What the model needs, and the NanoBench column(s) it comes from.
NANOBENCH = {
    "t": ("t",),
    "gyro": ("imu_gyro_x", "imu_gyro_y", "imu_gyro_z"),
    "acc": ("imu_acc_x", "imu_acc_y", "imu_acc_z"),
    "motors": ("motor_motor_m1", "motor_motor_m2", "motor_motor_m3", "motor_motor_m4"),
    "vbat": ("pwr_pm_vbat",),
    "quat": ("qw", "qx", "qy", "qz"),          # stored scalar-last in the file; read scalar-first
    "pos": ("px", "py", "pz"),
}
FORMATS = {"nanobench": {"columns": NANOBENCH, "acc_unit": "g"}}
BINARY_FORMATS = ("crazyflie_usd", "px4_ulog")
OPTIONAL = ("vbat", "quat", "pos")
# What each FlightLog channel is, in words, for messages and notes.
CHANNEL_WORDS = {"gyro": "gyro", "acc": "accelerometer", "motors": "motor commands",
                 "vbat": "battery voltage", "quat": "attitude", "pos": "position"}
# The micro-SD deck's variables (firmware log names) for each key, in their logged units.
USD_DEFAULTS = {"gyro": ("gyro.x", "gyro.y", "gyro.z"), "acc": ("acc.x", "acc.y", "acc.z"),
                "motors": ("motor.m1", "motor.m2", "motor.m3", "motor.m4"),
                "vbat": ("pm.vbat",),
                "quat": ("stateEstimate.qw", "stateEstimate.qx", "stateEstimate.qy",
                         "stateEstimate.qz"),
                "pos": ("stateEstimate.x", "stateEstimate.y", "stateEstimate.z")}
DEG = 3.141592653589793 / 180.0
# PX4 body FRD → dcjax FLU and world NED → a z-up world (x north, y west, z up): flip y and z.
FRD_TO_FLU = (1.0, -1.0, -1.0)
# Identification resolves a dead time of milliseconds only from logs at least this fast; a log
# whose stamps jitter around that rate meets it (a 100 Hz NanoBench log measures 99.99 Hz).
MIN_IDENTIFY_HZ = 100.0
RATE_TOL = 0.05


def too_slow(rate_hz: float) -> bool:
    """A channel logged too slowly to identify a dead time from."""
    return rate_hz < MIN_IDENTIFY_HZ * (1.0 - RATE_TOL)
ACC_UNITS = {"g": GRAVITY, "m/s2": 1.0}
# Plausible ranges in SI units: beyond them a column is in other units or broken.
LIMITS = {"gyro": (-35.0, 35.0, "rad/s (a 2000 deg/s gyro)"),
          "acc": (-16 * GRAVITY, 16 * GRAVITY, "m/s² (a 16 g accelerometer)"),
          "motors": (0.0, 65535.0, "command units (PWM 0-65535)"),
          "vbat": (2.5, 5.0, "V (one LiPo cell)")}
QUAT_NORM_TOL = 1e-2
MAX_ROWS_NAMED = 5
# Onboard log dropouts (docs/identify.md): when a vehicle's onboard streams stop while motion
# capture goes on, an aligner may fill the onboard columns by linear extrapolation (NanoBench's
# do: motor commands then run past 0-65535). A live onboard stream (the noisy IMU, the motors in
# flight, the estimate) never lies on one straight line in time for long: the gaps an aligner
# bridges by interpolation last up to 0.3 s in the NanoBench logs. A run this long is a dropout.
DROPOUT_S = 0.5
# collinear: the slope changes by less than this fraction of the stream's typical slope change
COLLINEAR_TOL = 1e-6
# the onboard streams checked in a NanoBench log beyond gyro, accelerometer and motors
NANOBENCH_ONBOARD = {
    "estimate": ("est_stateEstimate_x", "est_stateEstimate_y", "est_stateEstimate_z",
                 "est_stateEstimate_vx", "est_stateEstimate_vy", "est_stateEstimate_vz"),
    "attitude": ("att_stateEstimate_roll", "att_stateEstimate_pitch", "att_stateEstimate_yaw"),
}


@dataclasses.dataclass(frozen=True)
class FlightLog:
    """One log in SI units (NumPy arrays, one row per sample).

    Attributes:
        path: the file.
        t: s from the first row, (N,), strictly increasing.
        gyro_b: body rates, rad/s, (N, 3).
        acc_b: body specific force (accelerometer), m/s², (N, 3).
        motors: per-motor commands in the log's units, (N, 4).
        vbat: battery voltage, V, (N,), or None when the log has none.
        quat: attitude, unit quaternion (w, x, y, z), body → world, (N, 4), or None.
        pos: position, world, m, (N, 3), or None.
        flight: (first, stop) rows of the longest run with every motor commanded (> 0).
        dropout_s: where the log's onboard streams drop out (s from the first row,
            `onboard_dropout`): the rows from there on are not in this FlightLog; None if none.
    """

    path: str
    t: np.ndarray
    gyro_b: np.ndarray
    acc_b: np.ndarray
    motors: np.ndarray
    vbat: np.ndarray | None
    quat: np.ndarray | None
    pos: np.ndarray | None
    flight: tuple
    dropout_s: float | None = None

    def missing(self) -> tuple:
        """The optional channels this log lacks ("vbat", "quat", "pos")."""
        return tuple(k for k in OPTIONAL if getattr(self, k) is None)


def _rows(mask) -> str:
    """Data rows (1-based, after the header, as a spreadsheet shows them) of a mask."""
    idx = np.nonzero(mask)[0]
    shown = ", ".join(str(i + 2) for i in idx[:MAX_ROWS_NAMED])
    more = f" and {len(idx) - MAX_ROWS_NAMED} more" if len(idx) > MAX_ROWS_NAMED else ""
    return f"row{'s' if len(idx) > 1 else ''} {shown}{more}"


def _read_csv(path: str):
    """The header and the rows of a CSV log. A last row with fewer fields than the header was
    cut mid-row (a log whose writing stopped): it is dropped, with a warning that names it
    (docs/errors.md)."""
    try:
        with open(path, newline="") as f:
            reader = csv.reader(f)
            header = next(reader, None)
            body = list(reader)
    except FileNotFoundError as exc:
        raise DcjaxError(f"flight log {path!r} does not exist") from exc
    except IsADirectoryError as exc:
        raise DcjaxError(f"flight log {path!r} is a folder, not a file") from exc
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise DcjaxError(f"flight log {path!r} cannot be read: {exc}") from exc
    if not header:
        raise DcjaxError(f"flight log {path!r} is empty")
    if body and len(body[-1]) < len(header):
        warnings.warn(f"flight log {path!r}: its last row (row {len(body) + 1}) is cut short "
                      f"({len(body[-1])} of {len(header)} fields): the row is dropped",
                      stacklevel=3)
        body = body[:-1]
    return header, body


def _column(path, header, body, name):
    k = header.index(name)
    out = np.empty(len(body))
    for r, row in enumerate(body):
        try:
            out[r] = float(row[k]) if k < len(row) and row[k].strip() else np.nan
        except ValueError:
            raise DcjaxError(f"flight log {path!r}: column {name!r}, row {r + 2}: "
                             f"{row[k]!r} is not a number") from None
    return out


def longest_run(mask) -> tuple[int, int]:
    """(first, stop) of the longest run of True in a boolean array ((0, 0) if none)."""
    best, start = (0, 0), None
    for i, v in enumerate(np.append(mask, False)):
        if v and start is None:
            start = i
        elif not v and start is not None:
            if i - start > best[1] - best[0]:
                best = (start, i)
            start = None
    return best


def onboard_dropout(t, streams: dict) -> float | None:
    """Where the first onboard dropout begins (s, on t's clock), or None: the first row of a run
    of at least DROPOUT_S in which every column of one stream ((N, k) arrays, rows at times t)
    lies on one straight line in time while one of them moves."""
    t = np.asarray(t, np.float64)
    if t.shape[0] < 3:
        return None
    first = None
    with np.errstate(divide="ignore", invalid="ignore"):
        for values in streams.values():
            values = np.asarray(values, np.float64).reshape(t.shape[0], -1)
            slope = np.diff(values, axis=0) / np.diff(t)[:, None]
            change = np.abs(np.diff(slope, axis=0))
            typical = np.nanstd(slope, axis=0) + 1e-300
            on_line = (np.all(change <= COLLINEAR_TOL * typical, axis=1)
                       & np.any(np.abs(slope[1:]) > 1e-3 * typical, axis=1))
            edges = np.flatnonzero(np.diff(np.r_[0, on_line.astype(int), 0])).reshape(-1, 2)
            for a, b in edges:            # rows a .. b + 1 are collinear
                if t[b + 1] - t[a] >= DROPOUT_S:
                    first = t[a] if first is None else min(first, t[a])
                    break
    return None if first is None else float(first)


def csv_dropout(path, header, body, t, gyro, acc, motors) -> float | None:
    """`onboard_dropout` of a CSV log (t: s from its first row): its IMU (gyro and acc, (N, 3)
    each) and motors (N, 4), and the NanoBench estimate and attitude where the header has
    them."""
    streams = {"imu": np.concatenate([gyro, acc], axis=1), "motors": motors}
    for name, cols in NANOBENCH_ONBOARD.items():
        if all(c in header for c in cols):
            streams[name] = np.stack([_column(path, header, body, c) for c in cols], axis=-1)
    return onboard_dropout(t, streams)


def _kept_rows(path, t, start, stop):
    """Rows with start <= t - t[0] <= stop (all rows when both are None)."""
    keep = np.ones(t.shape, bool)
    if start is None and stop is None:
        return keep
    if not np.isfinite(t[0]):
        raise DcjaxError(f"flight log {path!r}: the first row's time is not a number, so "
                         f"start/stop cannot be applied")
    rel = t - t[0]
    if start is not None:
        keep &= rel >= start
    if stop is not None:
        keep &= rel <= stop
    if keep.sum() < 2:
        raise DcjaxError(f"flight log {path!r}: start = {start}, stop = {stop} keep "
                         f"{int(keep.sum())} row(s); the log spans {np.nanmax(rel):.3f} s")
    return keep


def load_log(path: str, fmt: str = "nanobench", columns: dict | None = None,
             acc_unit: str | None = None, start: float | None = None,
             stop: float | None = None) -> FlightLog:
    """Read and validate a flight log. Raises DcjaxError naming the file, column and rows for
    missing columns, non-numbers, NaNs, time that does not increase, values out of a plausible
    range (wrong units), a quaternion that is not unit, and a log with no flight segment.

    start, stop: keep only the rows with start <= t - t_first <= stop (s), e.g. to cut off a
    corrupted tail; the checks then apply to the rows kept. Row numbers stay the file's.
    """
    if fmt == "crazyflie_usd":
        return _usd_log(path, columns, start, stop)
    if fmt == "px4_ulog":
        return _ulog_log(path, start, stop)
    if columns is None:
        if fmt not in FORMATS:
            raise DcjaxError(f"format must be one of {sorted(FORMATS)} or a [columns] table, "
                             f"got {fmt!r}")
        columns, acc_unit = FORMATS[fmt]["columns"], acc_unit or FORMATS[fmt]["acc_unit"]
    check_keys("[columns]", columns, NANOBENCH)
    acc_unit = acc_unit or "m/s2"
    if acc_unit not in ACC_UNITS:
        raise DcjaxError(f"acc_unit must be one of {sorted(ACC_UNITS)}, got {acc_unit!r}")
    header, body = _read_csv(path)
    wanted = {key: tuple(columns.get(key, NANOBENCH[key])) for key in NANOBENCH}
    missing = [c for cols in wanted.values() for c in cols if c not in header]
    if missing:
        raise DcjaxError(f"flight log {path!r} lacks column(s) {missing}")
    if not body:
        raise DcjaxError(f"flight log {path!r} has a header but no rows")
    data = {key: np.stack([_column(path, header, body, c) for c in cols], axis=-1)
            for key, cols in wanted.items()}
    keep = _kept_rows(path, data["t"][:, 0], start, stop)
    dropout = csv_dropout(path, header, body, data["t"][:, 0] - data["t"][0, 0], data["gyro"],
                          data["acc"], data["motors"])
    if dropout is not None:
        keep &= data["t"][:, 0] - data["t"][0, 0] < dropout
        if keep.sum() < 2:
            raise DcjaxError(f"flight log {path!r}: its onboard streams drop out at "
                             f"{dropout:.2f} s (the rows from there on lie on a straight line: "
                             f"filled in, not logged), before the rows asked for")
    for key, cols in wanted.items():
        arr = data[key]
        for j, c in enumerate(cols):
            bad = ~np.isfinite(arr[:, j]) & keep
            if np.any(bad):
                raise DcjaxError(f"flight log {path!r}: column {c!r} is empty or NaN at "
                                 f"{_rows(bad)}")
        data[key] = arr
    first_row = int(np.argmax(keep))
    data = {key: arr[keep] for key, arr in data.items()}
    _rows_from = lambda mask: _rows(np.concatenate([np.zeros(first_row, bool), mask]))  # noqa: E731
    t = data["t"][:, 0]
    step = np.diff(t)
    if np.any(step <= 0):
        raise DcjaxError(f"flight log {path!r}: column {wanted['t'][0]!r} must increase "
                         f"strictly; it does not at {_rows_from(np.append(step <= 0, False))}")
    data["acc"] = data["acc"] * ACC_UNITS[acc_unit]
    for key, (low, high, unit) in LIMITS.items():
        arr = data[key].reshape(len(t), -1)
        for j, c in enumerate(wanted[key]):
            out = (arr[:, j] < low) | (arr[:, j] > high)
            if np.any(out):
                raise DcjaxError(f"flight log {path!r}: column {c!r} is outside [{low:g}, "
                                 f"{high:g}] {unit} at {_rows_from(out)} (values "
                                 f"{arr[out, j][:3].tolist()}): check its units")
    norm = np.linalg.norm(data["quat"], axis=1)
    off = np.abs(norm - 1.0) > QUAT_NORM_TOL
    if np.any(off):
        raise DcjaxError(f"flight log {path!r}: quaternion {list(wanted['quat'])} is not unit at "
                         f"{_rows_from(off)} (norm {norm[off][:3].tolist()})")
    flight = longest_run(np.all(data["motors"] > 0, axis=1))
    if flight[1] - flight[0] < 2:
        raise DcjaxError(f"flight log {path!r} has no flight segment: no two consecutive rows "
                         f"with every motor command > 0 in {list(wanted['motors'])}")
    return FlightLog(path=path, t=t - t[0], gyro_b=data["gyro"], acc_b=data["acc"],
                     motors=data["motors"], vbat=data["vbat"][:, 0], quat=data["quat"],
                     pos=data["pos"], flight=flight, dropout_s=dropout)


# A pose-less log's flight bridges all-motors-off gaps up to this long (s): an excitation cuts
# the motors in flight for 0.06-0.25 s (the micro-SD logs), while a vehicle with its motors off
# for 0.5 s would fall g t²/2 = 1.2 m, so a longer gap is a landing.
MAX_CUT_S = 0.5


def bridged(mask, t, gap: float):
    """mask with its runs of False shorter than `gap` seconds between two True runs set True."""
    out = np.array(mask, bool)
    edges = np.flatnonzero(np.diff(np.r_[1, out.astype(int), 1]))
    for r0, r1 in edges.reshape(-1, 2):          # each run of False, [r0, r1)
        if r0 > 0 and r1 < out.size and t[r1] - t[r0 - 1] <= gap:
            out[r0:r1] = True
    return out


def _flight_of(path, motors, names, t, posed: bool) -> tuple:
    """The flight segment: the longest run with every motor commanded, as for CSV logs, when
    the log has a pose to gate the airborne part on; without one, the longest run with any
    motor commanded, bridging motor cuts under MAX_CUT_S (an excitation manoeuvre drives single
    motors, or all of them, to zero in flight)."""
    on = np.all(motors > 0, axis=1) if posed else bridged(np.any(motors > 0, axis=1), t,
                                                          MAX_CUT_S)
    flight = longest_run(on)
    if flight[1] - flight[0] < 2:
        raise DcjaxError(f"flight log {path!r} has no flight segment: no two consecutive rows "
                         f"with {'every' if posed else 'any'} motor command > 0 in "
                         f"{list(names)}")
    return flight


def _checked(path, data, names):
    """The LIMITS checks of `load_log` on arrays already in SI units."""
    for key, (low, high, unit) in LIMITS.items():
        if data.get(key) is None:
            continue
        arr = data[key].reshape(len(data[key]), -1)
        for j, c in enumerate(names[key]):
            out = (arr[:, j] < low) | (arr[:, j] > high) | ~np.isfinite(arr[:, j])
            if np.any(out):
                first = int(np.argmax(out))
                raise DcjaxError(f"flight log {path!r}: {c!r} is outside [{low:g}, {high:g}] "
                                 f"{unit} or not finite at sample {first} (value "
                                 f"{arr[first, j]:g}): check its units")


def _usd_log(path, columns, start, stop) -> FlightLog:
    """A micro-SD log on its own samples: acc g → m/s², gyro deg/s → rad/s. start and stop
    are seconds from the first sample, as for CSV logs."""
    from dcjax.sysid.usd import read_usd

    log = read_usd(path)
    names = dict(USD_DEFAULTS)
    if columns is not None:
        check_keys("[columns]", columns, NANOBENCH)
        names.update({k: tuple(v) for k, v in columns.items() if k != "t"})
    required = ("gyro", "acc", "motors") + tuple(columns or ())   # and every key mapped
    for key, vars_ in names.items():
        unknown = [v for v in vars_ if v not in log.values]
        if unknown and (key in required or len(unknown) < len(vars_)):
            raise DcjaxError(f"micro-SD log {path!r} has no variable(s) {unknown} for {key}; "
                             f"it logs {sorted(log.values)}")
    clock = log.times[names["gyro"][0]]
    step = np.diff(clock)
    if np.any(step <= 0):
        raise DcjaxError(f"micro-SD log {path!r}: time stamps do not increase at sample "
                         f"{int(np.argmax(step <= 0)) + 1}")
    keep = _kept_rows(path, clock, start, stop)
    t = clock[keep]
    data = {}
    for key, vars_ in names.items():
        if not all(v in log.values for v in vars_):
            data[key] = None
            continue
        # a variable of the gyro's event shares its samples; another event's is resampled
        cols = [log.values[v][keep] if log.times[v] is clock else
                np.interp(t, log.times[v], log.values[v]) for v in vars_]
        data[key] = np.stack(cols, axis=-1)
    data["gyro"] = data["gyro"] * DEG
    data["acc"] = data["acc"] * GRAVITY
    if data["vbat"] is not None:
        data["vbat"] = data["vbat"][:, 0]
    _checked(path, data, names)
    return FlightLog(path=path, t=t - t[0], gyro_b=data["gyro"], acc_b=data["acc"],
                     motors=data["motors"], vbat=data["vbat"], quat=data["quat"],
                     pos=data["pos"], flight=_flight_of(path, data["motors"], names["motors"],
                                                        t, posed=data["pos"] is not None))


def _ulog_log(path, start, stop) -> FlightLog:
    """A PX4 ULog on its gyro's samples, in dcjax's frames. Refuses a log whose motor or rate
    topics are logged below MIN_IDENTIFY_HZ (the defaults log them at 10-50 Hz)."""
    from dcjax.sysid.ulog import TOPICS, rate_hz, read_ulog, source

    _, topics = read_ulog(path)
    src = {key: source(topics, key) for key in TOPICS}
    lacking = [" or ".join(t for t, _ in TOPICS[k]) for k in ("motors", "gyro") if not src[k]]
    if lacking:
        raise DcjaxError(f"ULog {path!r} has no {' and no '.join(lacking)} topic: "
                         "identification needs the motor commands and body rates")
    rates = {src[k][0]: rate_hz(topics[src[k][0]][0]) for k in ("motors", "gyro")}
    if any(too_slow(r) for r in rates.values()):
        found = ", ".join(f"{n} at {r:.3g} Hz" for n, r in sorted(rates.items()))
        raise DcjaxError(f"ULog {path!r} logs {found}: identification needs "
                         f"{MIN_IDENTIFY_HZ:g} Hz or more; log with the system-identification "
                         f"bit of SDLOG_PROFILE")
    t_g = topics[src["gyro"][0]][0]
    keep = _kept_rows(path, t_g, start, stop)
    t = t_g[keep]

    def on_gyro_clock(key, fields):
        """The key's fields resampled onto the kept gyro samples, (N, len(fields))."""
        if src[key] is None:
            return None
        t_k, values = topics[src[key][0]]
        return np.stack([np.interp(t, t_k, values[f]) for f in fields], axis=-1)

    flip = np.array(FRD_TO_FLU)
    vector = lambda key, n: [f"{src[key][1]}[{i}]" for i in range(n)] if src[key] else []  # noqa: E731
    gyro_b = on_gyro_clock("gyro", vector("gyro", 3)) * flip
    acc_b = on_gyro_clock("acc", vector("acc", 3)) * flip
    cmd = on_gyro_clock("motors", vector("motors", 4))
    vbat = on_gyro_clock("vbat", ["voltage_v"])
    vbat = None if vbat is None else vbat[:, 0]
    quat = on_gyro_clock("quat", vector("quat", 4))
    if quat is not None:                 # FRD/NED → FLU/z-up: (w, x, -y, -z)
        quat = quat * np.array([1.0, 1.0, -1.0, -1.0])
        quat = quat / np.linalg.norm(quat, axis=1, keepdims=True)
    pos = on_gyro_clock("pos", ["x", "y", "z"])
    pos = None if pos is None else pos * flip
    motors = src["motors"][0]
    return FlightLog(path=path, t=t - t[0], gyro_b=gyro_b, acc_b=acc_b, motors=cmd, vbat=vbat,
                     quat=quat, pos=pos, flight=_flight_of(path, cmd, (motors,) * 4, t,
                                                           posed=pos is not None))
