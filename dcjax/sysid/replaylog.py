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
from dcjax.sysid.flightlog import NANOBENCH, _column, _read_csv, load_log

# NanoBench columns replay reads beyond the FlightLog's (firmware log names in the comments)
SETPOINT = ("sp_ctrltarget_x", "sp_ctrltarget_y", "sp_ctrltarget_z")   # ctrltarget.x/y/z, m
SETPOINT_YAW = "sp_ctrltarget_yaw"                                      # ctrltarget.yaw, deg
VELOCITY = ("vx", "vy", "vz")                                           # Vicon, m/s, world
ESTIMATE = ("est_stateEstimate_x", "est_stateEstimate_y", "est_stateEstimate_z")
ESTIMATE_VELOCITY = ("est_stateEstimate_vx", "est_stateEstimate_vy", "est_stateEstimate_vz")
ESTIMATE_YAW = "att_stateEstimate_yaw"                                  # deg
# controller.roll / .pitch: the attitude the position loop asks (deg, pitch in the firmware's
# inverted sign); controller.cmd_thrust: the thrust command in counts (controller_pid.c)
COMMANDS = ("pid_controller_roll", "pid_controller_pitch", "pid_controller_cmd_thrust")

# The segment rule (docs/replay.md): where the setpoint moves at cruise altitude.
CRUISE_TOL_M = 0.05          # |setpoint z − cruise altitude| within this
MOVING_MPS = 0.05            # setpoint horizontal speed (0.5 s moving average) above this
BRIDGE_S = 1.0               # pauses shorter than this do not end the segment
MIN_SEGMENT_S = 2.0
ESTIMATE_LIMIT_M = 1.0       # onboard estimate and Vicon further apart than this: excluded
AIRBORNE_M = 0.2             # above the first row's height: the vehicle flies
# A thrust command of 0 on more than this share of the segment's rows with all motors running:
# the PID cascade (which resets itself at a thrust command of 0) did not fly or log them.
UNLOGGED_SHARE = 0.5


@dataclasses.dataclass(frozen=True)
class LoopHistory:
    """What the position loop saw and commanded from its last reset to the segment's start:
    controller_pid.c resets every PID while its thrust command is 0, so the rows after the last
    such row before the segment hold all the loop's memory (SI units and degrees, NumPy).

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
        history: the position loop's inputs and commands from its last reset to the segment's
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
    history: LoopHistory | None
    excluded: str | None

    @property
    def segment_s(self) -> tuple[float, float]:
        return float(self.t[0]), float(self.t[-1])


def _runs(mask):
    edges = np.flatnonzero(np.diff(np.r_[0, mask.astype(int), 0]))
    return edges.reshape(-1, 2)


def moving_segment(t, setpoint, motors_on) -> tuple[int, int] | None:
    """The rows where the setpoint moves at cruise altitude: cruise is the median setpoint
    height while the motors run; moving is a horizontal setpoint speed over MOVING_MPS
    (averaged over 0.5 s); pauses under BRIDGE_S are bridged; the longest such run. None if
    there is none of MIN_SEGMENT_S."""
    if not np.any(motors_on):
        return None
    cruise = np.median(setpoint[motors_on, 2])
    speed = np.linalg.norm(np.gradient(setpoint[:, :2], t, axis=0), axis=1)
    width = max(int(round(0.5 / max(np.median(np.diff(t)), 1e-6))), 1)
    speed = np.convolve(speed, np.ones(width) / width, mode="same")
    good = (np.abs(setpoint[:, 2] - cruise) < CRUISE_TOL_M) & (speed > MOVING_MPS) & motors_on
    runs = _runs(good)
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


def _rows_between(t, start, stop):
    a = int(np.searchsorted(t, start - 1e-9)) if start is not None else 0
    b = int(np.searchsorted(t, stop + 1e-9)) if stop is not None else len(t)
    return a, b


def load_replay_flight(path: str, fmt: str = "nanobench", start: float | None = None,
                       stop: float | None = None) -> ReplayFlight:
    """Read a flight's segment for replay. start/stop (s from the first row) override the
    segment rule. A flight whose onboard estimate leaves Vicon by over ESTIMATE_LIMIT_M in the
    segment is returned excluded; otherwise the segment's rows are checked as identify checks
    a log (`load_log`). Raises DcjaxError for a format without setpoints, missing columns, a
    flight that never leaves the ground and a segment with no moving setpoint."""
    if fmt != "nanobench":
        raise DcjaxError(f"replay needs a log with pose and position setpoints (NanoBench CSV); "
                         f"a {fmt!r} log has no setpoint channels")
    header, body = _read_csv(path)
    needed = (("t", "px", "py", "pz") + NANOBENCH["motors"] + SETPOINT + (SETPOINT_YAW,)
              + VELOCITY + ESTIMATE + ESTIMATE_VELOCITY + (ESTIMATE_YAW,) + COMMANDS)
    missing = [c for c in needed if c not in header]
    if missing:
        raise DcjaxError(f"flight log {path!r} lacks column(s) {missing}: replay needs the "
                         f"setpoints, the velocity, the onboard estimate and the controller's "
                         f"commands")
    col = lambda names: np.stack([_column(path, header, body, c) for c in names], -1)  # noqa: E731
    t = _column(path, header, body, "t")
    t = t - t[0]
    pos, motors = col(("px", "py", "pz")), col(NANOBENCH["motors"])
    setpoint, velocity, commands = col(SETPOINT), col(VELOCITY), col(COMMANDS)
    estimate, estimate_vel = col(ESTIMATE), col(ESTIMATE_VELOCITY)
    yaw = np.radians(_column(path, header, body, SETPOINT_YAW))
    on = np.all(motors > 0, axis=1)
    if not np.any(on & (pos[:, 2] > pos[0, 2] + AIRBORNE_M)):
        raise DcjaxError(f"flight log {path!r}: the vehicle never leaves the ground (Vicon z "
                         f"never {AIRBORNE_M:g} m above its first row with the motors on)")
    if start is not None or stop is not None:
        a, b = _rows_between(t, start, stop)
        if b - a < 2:
            raise DcjaxError(f"flight log {path!r}: start = {start}, stop = {stop} keep under two "
                             f"rows; the log spans {t[-1]:.3f} s")
    else:
        segment = moving_segment(t, setpoint, on)
        if segment is None:
            raise DcjaxError(f"flight log {path!r}: no segment where the setpoint moves at cruise "
                             f"altitude (over {MOVING_MPS:g} m/s for {MIN_SEGMENT_S:g} s); give "
                             f"start and stop")
        a, b = segment
    rows = slice(a, b)
    gap = np.linalg.norm(estimate[rows] - pos[rows], axis=1)
    excluded = None
    unlogged = np.mean((commands[rows, 2] == 0) & on[rows])
    if not np.all(np.isfinite(gap)) or np.max(gap) > ESTIMATE_LIMIT_M:
        worst = int(np.nanargmax(gap)) if np.any(np.isfinite(gap)) else 0
        excluded = (f"the onboard estimate and Vicon disagree by {np.nanmax(gap):.2f} m at "
                    f"t = {t[a + worst]:.2f} s (over {ESTIMATE_LIMIT_M:g} m): the firmware flew "
                    f"on an estimate the replay cannot know")
    elif unlogged > UNLOGGED_SHARE:
        excluded = (f"the logged thrust command ({COMMANDS[2]}) is 0 on {unlogged:.0%} of the "
                    f"segment's rows while all four motors run: the PID cascade, which resets "
                    f"at a thrust command of 0, did not fly these rows or did not log them")
    if excluded is not None:
        quat, gyro, vbat = (col(NANOBENCH["quat"])[rows], col(NANOBENCH["gyro"])[rows],
                            col(NANOBENCH["vbat"])[rows, 0])
        history = None
    else:
        log = load_log(path, fmt, start=float(t[a]), stop=float(t[b - 1]))
        quat, gyro, vbat = log.quat, log.gyro_b, log.vbat
        if log.t.shape[0] != b - a:
            raise DcjaxError(f"flight log {path!r}: the segment's rows could not be checked")
        resets = np.flatnonzero(commands[:a, 2] == 0)
        past = slice(int(resets[-1]) + 1 if len(resets) else 0, a)
        history = LoopHistory(t=t[past], setpoint=setpoint[past], estimate=estimate[past],
                              estimate_vel=estimate_vel[past],
                              estimate_yaw=_column(path, header, body, ESTIMATE_YAW)[past],
                              commands=commands[past])
    return ReplayFlight(path=path, t=t[rows], pos=pos[rows], vel=velocity[rows], quat=quat,
                        gyro=gyro, motors=motors[rows], vbat=vbat, setpoint=setpoint[rows],
                        setpoint_yaw=yaw[rows], estimate=estimate[rows],
                        estimate_vel=estimate_vel[rows],
                        commands=commands[rows], history=history, excluded=excluded)
