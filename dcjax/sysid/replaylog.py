"""A logged closed-loop flight for `dcjax replay`: what the vehicle was asked to do, what it did,
and the segment to re-fly (docs/replay.md).

Beyond a `FlightLog` (IMU, motors, battery, Vicon pose) replay needs the position and yaw
setpoints, the world velocity, and, to trace a mismatch to its stage, the onboard estimate and
the cascade's logged intermediate commands. NanoBench logs carry all of them; other formats
have no setpoints and are refused with the reason.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from dcjax.errors import DcjaxError
from dcjax.sysid.flightlog import (
    NANOBENCH,
    _column,
    _read_csv,
    _rows,
    csv_dropout,
    load_log,
)

# NanoBench columns replay reads beyond the FlightLog's (firmware log names in the comments)
SETPOINT = ("sp_ctrltarget_x", "sp_ctrltarget_y", "sp_ctrltarget_z")   # ctrltarget.x/y/z, m
SETPOINT_YAW = "sp_ctrltarget_yaw"                                      # ctrltarget.yaw, deg
VELOCITY = ("vx", "vy", "vz")                                           # Vicon, m/s, world
ESTIMATE = ("est_stateEstimate_x", "est_stateEstimate_y", "est_stateEstimate_z")
ESTIMATE_VELOCITY = ("est_stateEstimate_vx", "est_stateEstimate_vy", "est_stateEstimate_vz")
ESTIMATE_YAW = "att_stateEstimate_yaw"                                  # deg
# controller.roll / .pitch: the attitude the PID's position loop asks (deg, pitch in the
# firmware's inverted sign); controller.cmd_thrust: the thrust command in counts (controller_pid.c)
COMMANDS = ("pid_controller_roll", "pid_controller_pitch", "pid_controller_cmd_thrust")

# The segment rule (docs/replay.md): after take-off, while the setpoint moves, before landing.
MOVING_MPS = 0.05            # setpoint horizontal speed (0.5 s moving average) above this
# ... with the setpoint height within the band it keeps while it moves (its 2nd to 98th
# percentile there) widened by this: a setpoint that jumps out of it (a landing) ends the segment
Z_BAND_TOL_M = 0.05
BRIDGE_S = 1.0               # pauses shorter than this do not end the segment
MIN_SEGMENT_S = 2.0
ESTIMATE_LIMIT_M = 1.0       # onboard estimate and Vicon further apart than this: excluded
AIRBORNE_M = 0.2             # above its height with the motors off: the vehicle flies
# Which controller flew a log: the PID cascade updates its `controller` log group (roll, pitch,
# yaw, cmd_thrust) at every tick; under any other controller the group stays at its last value
# from before take-off. Changing on fewer than this share of the rows in flight: frozen.
UPDATING_SHARE = 0.01


@dataclasses.dataclass(frozen=True)
class LoopHistory:
    """What the controller saw and commanded from its last reset to the segment's start: the
    firmware's controllers reset every integral while their thrust command is 0 (the PID's is
    logged; the Mellinger's is not, and is 0 while the motors are off), so the rows after the
    last such row before the segment hold all the memory (SI units and degrees, NumPy).

    Attributes:
        t (M,) s from the log's first row; setpoint (M, 3) m; estimate, estimate_vel (M, 3) the
        onboard estimate, m and m/s, world; estimate_yaw (M,) deg; commands (M, 3) the logged
        roll, pitch (deg) and thrust (counts). M = 0 where the segment starts at a reset.
    """

    t: np.ndarray
    setpoint: np.ndarray
    estimate: np.ndarray
    estimate_vel: np.ndarray
    estimate_yaw: np.ndarray
    commands: np.ndarray


@dataclasses.dataclass(frozen=True)
class ReplayFlight:
    """One flight's segment rows (t in s from the log's first row; SI units, NumPy).

    Attributes:
        t (N,); pos, vel (N, 3) Vicon, world; quat (N, 4) (w, x, y, z); gyro (N, 3) rad/s body;
        motors (N, 4) PWM M1..M4; vbat (N,) V; setpoint (N, 3) m; setpoint_yaw (N,) rad;
        estimate, estimate_vel (N, 3) m and m/s, the onboard estimate, world; commands (N, 3)
        the logged roll and pitch (deg) and thrust (counts) commands.
        controller: the firmware controller that re-flies it.
        logged_controller: the controller the log shows (`logged_controller`).
        dropout_s: where the onboard streams drop out (s, `flightlog.onboard_dropout`), or
            None; no row from there on is read.
        history: the controller's inputs and commands from its last reset to the segment's
            start (`LoopHistory`); None where the flight is excluded.
        excluded: None, or the reason the flight is not re-flown (a check on the log itself;
            its rows are then as logged, unchecked).
    """

    path: str
    t: np.ndarray
    pos: np.ndarray
    vel: np.ndarray
    quat: np.ndarray
    gyro: np.ndarray
    motors: np.ndarray
    vbat: np.ndarray
    setpoint: np.ndarray
    setpoint_yaw: np.ndarray
    estimate: np.ndarray
    estimate_vel: np.ndarray
    commands: np.ndarray
    controller: str
    logged_controller: str
    dropout_s: float | None
    history: LoopHistory | None
    excluded: str | None

    @property
    def segment_s(self) -> tuple[float, float]:
        return float(self.t[0]), float(self.t[-1])


FEEDFORWARD_WINDOW_S = 0.25    # the local quadratic fit's span
SETPOINT_JUMP_M = 0.1          # a setpoint step larger than this between samples is a jump


def setpoint_feedforward(t, setpoint, window_s: float = FEEDFORWARD_WINDOW_S) -> np.ndarray:
    """The setpoint's velocity and acceleration, (N, 6), m/s and m/s², world: the derivatives
    of a quadratic fitted by least squares to the samples within ±window_s/2 of each (the
    logged setpoints arrive unevenly, so a plain difference is noise), and zero within a window
    of a jump (a step of more than SETPOINT_JUMP_M between samples, as where a flight's path
    begins away from the vehicle), which has no velocity to send."""
    t = np.asarray(t, np.float64)
    x = np.asarray(setpoint, np.float64)
    half = 0.5 * window_s
    lo = np.searchsorted(t, t - half, side="left")
    hi = np.searchsorted(t, t + half, side="right")
    out = np.zeros((t.shape[0], 6))
    for i in range(t.shape[0]):
        dt = t[lo[i]:hi[i]] - t[i]
        if dt.shape[0] < 3:
            continue
        basis = np.stack([np.ones_like(dt), dt, dt * dt], -1)
        coef = np.linalg.lstsq(basis, x[lo[i]:hi[i]], rcond=None)[0]
        out[i, :3], out[i, 3:] = coef[1], 2.0 * coef[2]
    steps = np.linalg.norm(np.diff(x, axis=0), axis=-1) > SETPOINT_JUMP_M
    for j in np.flatnonzero(steps):
        out[(t >= t[j] - window_s) & (t <= t[j + 1] + window_s)] = 0.0
    return out


def _runs(mask):
    edges = np.flatnonzero(np.diff(np.r_[0, mask.astype(int), 0]))
    return edges.reshape(-1, 2)


def moving_segment(t, setpoint, motors_on) -> tuple[int, int] | None:
    """The rows where the setpoint moves in flight: a horizontal setpoint speed over
    MOVING_MPS (averaged over 0.5 s) with every motor running and the setpoint height inside
    the band it keeps while it moves (Z_BAND_TOL_M), so take-off and landing are outside and a
    path that climbs or dips (a trefoil, a helix) is inside; pauses under BRIDGE_S are
    bridged; the longest such run. None if there is none of MIN_SEGMENT_S."""
    if not np.any(motors_on):
        return None
    speed = np.linalg.norm(np.gradient(setpoint[:, :2], t, axis=0), axis=1)
    width = max(int(round(0.5 / max(np.median(np.diff(t)), 1e-6))), 1)
    speed = np.convolve(speed, np.ones(width) / width, mode="same")
    moving = (speed > MOVING_MPS) & motors_on
    if not np.any(moving):
        return None
    low, high = np.percentile(setpoint[moving, 2], [2.0, 98.0])
    runs = _runs(moving & (setpoint[:, 2] > low - Z_BAND_TOL_M)
                 & (setpoint[:, 2] < high + Z_BAND_TOL_M))
    if not len(runs):
        return None
    merged = [list(runs[0])]
    for a, b in runs[1:]:
        if t[a] - t[merged[-1][1] - 1] < BRIDGE_S:
            merged[-1][1] = b
        else:
            merged.append([a, b])
    a, b = max(merged, key=lambda r: t[r[1] - 1] - t[r[0]])
    if t[b - 1] - t[a] < MIN_SEGMENT_S:
        return None
    return int(a), int(b)


def logged_controller(commands, in_flight) -> str:
    """The firmware controller a NanoBench log shows: "crazyflie_pid" where its controller log
    group (`COMMANDS`, (N, 3)) changes on at least UPDATING_SHARE of the rows in flight,
    "crazyflie_mellinger" where it stays frozen (a frozen group shows a controller other than
    the PID; of the firmware's, the NanoBench flights use the Mellinger)."""
    rows = np.asarray(commands)[np.asarray(in_flight, bool)]
    if rows.shape[0] < 2:
        return "crazyflie_pid"
    changed = np.any(np.diff(rows, axis=0) != 0, axis=1)
    return "crazyflie_pid" if np.mean(changed) >= UPDATING_SHARE else "crazyflie_mellinger"


CONTROLLER_WORDS = {"crazyflie_pid": "the PID cascade (its controller log group updates in "
                                     "flight)",
                    "crazyflie_mellinger": "a controller other than the PID, the Mellinger on "
                                           "NanoBench (its controller log group stays frozen "
                                           "in flight)"}


def _rows_between(t, start, stop):
    a = int(np.searchsorted(t, start - 1e-9)) if start is not None else 0
    b = int(np.searchsorted(t, stop + 1e-9)) if stop is not None else len(t)
    return a, b


def _check_bounds(path, t, start, stop):
    """start < stop, both within the log's time span."""
    span = f"the log spans 0 to {t[-1]:.3f} s"
    for name, value in (("start", start), ("stop", stop)):
        if value is not None and not 0.0 <= value <= t[-1]:
            raise DcjaxError(f"flight log {path!r}: {name} = {value:g} s lies outside the log "
                             f"({span})")
    if start is not None and stop is not None and not start < stop:
        raise DcjaxError(f"flight log {path!r}: start = {start:g} s must be before stop = "
                         f"{stop:g} s")


def load_replay_flight(path: str, fmt: str = "nanobench", start: float | None = None,
                       stop: float | None = None,
                       controller: str = "crazyflie_pid") -> ReplayFlight:
    """Read a flight's segment for replay by `controller` ("crazyflie_pid",
    "crazyflie_mellinger", or "from_log": the one the log shows, `logged_controller`).

    start/stop (s from the first row, within the log) override the segment rule. The segment
    ends before an onboard dropout (`flightlog.onboard_dropout`). A flight that cannot be
    re-flown is returned excluded, with the reason: it never leaves the ground, has no moving
    segment, drops out before its segment, was flown by a controller other than `controller`,
    or its onboard estimate leaves Vicon by over ESTIMATE_LIMIT_M (or is not a number) in the
    segment. Otherwise the segment's rows are checked as identify checks a log (`load_log`).
    Raises DcjaxError for a format without setpoints, an unreadable file, missing columns and
    start/stop outside the log."""
    if fmt != "nanobench":
        raise DcjaxError(f"replay needs a log with pose and position setpoints (NanoBench CSV); "
                         f"a {fmt!r} log has no setpoint channels")
    header, body = _read_csv(path)
    needed = (("t", "px", "py", "pz") + NANOBENCH["motors"] + NANOBENCH["gyro"]
              + NANOBENCH["acc"] + SETPOINT + (SETPOINT_YAW,) + VELOCITY + ESTIMATE
              + ESTIMATE_VELOCITY + (ESTIMATE_YAW,) + COMMANDS)
    missing = [c for c in needed if c not in header]
    if missing:
        raise DcjaxError(f"flight log {path!r} lacks column(s) {missing}: replay needs the "
                         f"setpoints, the velocity, the onboard estimate and the controller's "
                         f"log group")
    if len(body) < 2:
        raise DcjaxError(f"flight log {path!r} has {len(body)} data row(s): a flight needs "
                         f"more")
    col = lambda names: np.stack([_column(path, header, body, c) for c in names], -1)  # noqa: E731
    t = _column(path, header, body, "t")
    if not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0):
        bad = ~np.isfinite(t) | np.append(False, ~(np.diff(t) > 0))
        raise DcjaxError(f"flight log {path!r}: column 't' must be numbers that increase "
                         f"strictly; it does not at {_rows(bad)}")
    t = t - t[0]
    _check_bounds(path, t, start, stop)
    pos, motors = col(("px", "py", "pz")), col(NANOBENCH["motors"])
    setpoint, velocity, commands = col(SETPOINT), col(VELOCITY), col(COMMANDS)
    estimate, estimate_vel = col(ESTIMATE), col(ESTIMATE_VELOCITY)
    yaw = np.radians(_column(path, header, body, SETPOINT_YAW))
    dropout = csv_dropout(path, header, body, t, col(NANOBENCH["gyro"]),
                          col(NANOBENCH["acc"]), motors)
    usable = t < dropout if dropout is not None else np.ones(t.shape, bool)
    on = np.all(motors > 0, axis=1) & usable
    shown = logged_controller(commands, on)
    flown = shown if controller == "from_log" else controller

    def result(rows, excluded, history=None, log=None):
        quat, gyro, vbat = ((log.quat, log.gyro_b, log.vbat) if log is not None else
                            (col(NANOBENCH["quat"])[rows], col(NANOBENCH["gyro"])[rows],
                             col(NANOBENCH["vbat"])[rows, 0]))
        return ReplayFlight(path=path, t=t[rows], pos=pos[rows], vel=velocity[rows], quat=quat,
                            gyro=gyro, motors=motors[rows], vbat=vbat, setpoint=setpoint[rows],
                            setpoint_yaw=yaw[rows], estimate=estimate[rows],
                            estimate_vel=estimate_vel[rows], commands=commands[rows],
                            controller=flown, logged_controller=shown, dropout_s=dropout,
                            history=history, excluded=excluded)

    everything = slice(0, len(t))
    # the ground: Vicon's height while the motors are off (a log that starts in flight has no
    # such row, and flies)
    off = ~np.all(motors > 0, axis=1)
    ground = np.min(pos[off, 2]) if np.any(off) else -np.inf
    if not np.any(on & (pos[:, 2] > ground + AIRBORNE_M)):
        return result(everything, f"the vehicle never leaves the ground (Vicon z never "
                                  f"{AIRBORNE_M:g} m above its height with the motors off"
                      + (f" before the onboard dropout at {dropout:.2f} s" if dropout else "")
                      + ")")
    if start is not None or stop is not None:
        a, b = _rows_between(t, start, stop)
    else:
        segment = moving_segment(t, setpoint, on)
        if segment is None:
            return result(everything, f"no segment where the setpoint moves in flight (over "
                                      f"{MOVING_MPS:g} m/s for {MIN_SEGMENT_S:g} s"
                          + (f" before the onboard dropout at {dropout:.2f} s" if dropout
                             else "") + "); give start and stop")
        a, b = segment
    b = min(b, int(np.sum(usable)))      # the rows before a dropout are a prefix
    if b - a < 2:
        return result(slice(a, max(b, a + 1)) if a < len(t) else everything,
                      f"the onboard streams drop out at {dropout:.2f} s, before the segment")
    rows = slice(a, b)
    if flown != shown:
        return result(rows, f"the log shows {CONTROLLER_WORDS[shown]}, not {flown}")
    named = {"px": pos[:, 0], "py": pos[:, 1], "pz": pos[:, 2],
             **{c: estimate[:, k] for k, c in enumerate(ESTIMATE)}}
    for column, values in named.items():
        bad = np.zeros(t.shape, bool)
        bad[rows] = ~np.isfinite(values[rows])
        if np.any(bad):
            return result(rows, f"column {column!r} is empty or not a number in the segment "
                                f"at {_rows(bad)}")
    gap = np.linalg.norm(estimate[rows] - pos[rows], axis=1)
    if np.max(gap) > ESTIMATE_LIMIT_M:
        worst = int(np.argmax(gap))
        return result(rows, f"the onboard estimate and Vicon disagree by {gap[worst]:.2f} m at "
                            f"t = {t[a + worst]:.2f} s (over {ESTIMATE_LIMIT_M:g} m): the "
                            f"firmware flew on an estimate the replay cannot know")
    log = load_log(path, fmt, start=float(t[a]), stop=float(t[b - 1]))
    if log.t.shape[0] != b - a:
        raise DcjaxError(f"flight log {path!r}: the segment's rows could not be checked")
    # the last reset before the segment: a PID thrust command of 0, or all motors off
    reset = (commands[:a, 2] == 0) if flown == "crazyflie_pid" else np.all(motors[:a] <= 0, 1)
    resets = np.flatnonzero(reset)
    past = slice(int(resets[-1]) + 1 if len(resets) else 0, a)
    history = LoopHistory(t=t[past], setpoint=setpoint[past], estimate=estimate[past],
                          estimate_vel=estimate_vel[past],
                          estimate_yaw=_column(path, header, body, ESTIMATE_YAW)[past],
                          commands=commands[past])
    return result(rows, None, history, log)
