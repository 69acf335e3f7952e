"""The identification model: logged motor commands → body rates and specific force (docs/model.md §8).

What `dcjax identify` fits to a flight log. Every piece is the simulator's own, applied to a
command history that is known in full instead of computed in the loop:

1. **Command → thrust.** The logged per-motor command goes through a documented map
   (`COMMAND_MAPS`) with its scale free: for the Crazyflie, Förster's quadratic in PWM, applied
   to the command at the voltage the motor sees (`vbat_ref` below).
2. **Delay and motor lag.** The thrust commands, resampled onto the physics grid (dt), go
   through Δ_η with the simulator's exact-arrival semantics (`delay.split_delay`: the command
   switches σ = frac·dt into a step) and its SBFOPDT solution (`motors.switched_motor_response`).
   Because the history is known, the ring buffer becomes a shift by whole ticks and the lag's
   recursion η_{k+1} = a·η_k + b_k an associative scan: O(log K) deep instead of K steps.
   The motors are not measured, so η runs over the whole log from its first sample.
3. **Rotation.** Short windows (multiple shooting) start from the measured body rates and the
   measured attitude and integrate the simulator's rigid-body step (`dynamics.rk4_step`) with
   the X-quad wrench (`vehicle.wrench_from_thrusts`), so drift cannot accumulate past a window.
4. **Specific force.** The accelerometer's z reads T/m (the chapter's model has no drag, so the
   specific force is exactly the thrust over the mass).
5. **Sensor filters** (optional, `WindowSpec.gyro_lowpass_hz` / `acc_lowpass_hz`). A flight
   controller low-passes its IMU before logging it (the Crazyflie firmware: 2nd-order
   Butterworth at 80 Hz on the gyro, 30 Hz on the accelerometer, run at its 1 kHz sensor rate).
   The predictions go through the same discrete filter (`lowpass_taps`) before they are compared,
   so that its group delay (2.8 and 7.5 ms) is not fitted as dead time. A window's rates then
   start from the true rates, estimated as the measured rates one group delay later, and the
   filter's memory before the window is filled the same way (`LogWindows.omega_hist`).

6. **Flapping moment** (optional, the free parameter `flapping_moment`). A rotor moving
   through the air flaps its disk back, away from the relative wind, and its drag acts off the
   centre of mass: a moment c·(v_b × e_z) that tilts the vehicle away from its horizontal
   velocity v_b (body frame). The chapter's plant has none; on the NanoBench logs it is most of
   the roll and pitch the commanded torques do not explain (docs/model.md §8). A window holds
   v_b at its start (from the differentiated Vicon position and the measured attitude).

A constant angular-acceleration bias per log and axis (a centre-of-mass offset, rotor-to-rotor
mismatch: what the firmware's rate integrators hold) is profiled out in closed form; it is
linear in the residual, so it costs nothing and adds no free parameter.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from dcjax.errors import DcjaxError
from dcjax.model.delay import split_delay
from dcjax.model.dynamics import RigidBodyState, flapping_torque, rk4_step
from dcjax.model.motors import switch_decays, switched_motor_response
from dcjax.model.pwm import (  # noqa: F401  (the maps are part of this module's interface)
    COMMAND_MAPS,
    DEFAULT_VBAT_REF,
    butterworth2,
    command_for_thrust,
    rotor_thrust,
)
from dcjax.model.rotation import quat_to_rotation
from dcjax.model.vehicle import Vehicle, wrench_from_thrusts
from dcjax.sysid.flightlog import FlightLog, longest_run

# NanoBench / Crazyflie motors M1 (front right), M2 (back right), M3 (back left), M4 (front
# left) as dcjax rotors 1..4 at 45°, 135°, 225°, 315° (front left first): the log's columns
# in the order [M4, M3, M2, M1] (Bitcraze, Crazyflie 2.x motor numbering; checked on the logs:
# docs/model.md §8).
NANOBENCH_MOTOR_ORDER = (4, 3, 2, 1)
CHANNELS = ("gyro_x", "gyro_y", "gyro_z", "acc_z")


def lowpass_taps(cutoff_hz: float, dt: float, tail: float = 1e-7) -> np.ndarray:
    """The impulse response of `butterworth2`, cut where the remaining |response| is below
    `tail` (its DC gain is then 1 to within 1e-6). cutoff_hz = 0: no filter ([1.0])."""
    if cutoff_hz == 0.0:
        return np.ones(1)
    b, (a1, a2) = butterworth2(cutoff_hz, dt)
    n = int(100.0 / (cutoff_hz * dt)) + 3        # ≫ the decay time 1/(ζ ω_c) = 1/(0.71·2π fc)
    h = np.zeros(n + 2)                          # h[i + 2]: the response at sample i
    for i in range(n):
        h[i + 2] = (b[i] if i < 3 else 0.0) - a1 * h[i + 1] - a2 * h[i]
    h = h[2:]
    remaining = np.cumsum(np.abs(h)[::-1])[::-1]
    return h[:int(np.argmax(remaining < tail))]


def group_delay(taps: np.ndarray, dt: float) -> float:
    """A filter's delay at low frequency (s): the centroid of its impulse response."""
    return float(np.sum(np.arange(taps.size) * taps) / np.sum(taps) * dt)


def causal_filter(x, taps: np.ndarray, history):
    """taps applied along axis 0 of x (T, ...), the samples before x[0] being `history`
    (P − 1, ...) with P = len(taps), oldest first: y[t] = Σ_j taps[j]·x[t − j]."""
    if taps.size == 1:
        return x * taps[0]
    full = jnp.concatenate([history, x])
    h = jnp.asarray(taps, x.dtype)
    conv = lambda col: jnp.convolve(col, h, mode="valid")  # noqa: E731  (length T)
    if x.ndim == 1:
        return conv(full)
    cols = full.reshape(full.shape[0], -1)
    return jax.vmap(conv, in_axes=1, out_axes=1)(cols).reshape(x.shape)


def _affine_compose(left, right):
    """(a1, b1) then (a2, b2) as one affine map x → a·x + b (for the associative scan)."""
    a1, b1 = left
    a2, b2 = right
    return a1 * a2, a2 * b1 + b2


def actuator_thrusts(thrust_cmd, mixer_delay, motor_gain, dt):
    """Rotor thrusts along a known command history, with the simulator's delay and lag.

    Args:
        thrust_cmd: (K, 4) commanded rotor thrusts, N, one per physics tick (held over it).
        mixer_delay: Δ_η, s; motor_gain: λ_η, 1/s; dt: the physics step, s.

    Returns:
        (eta_start, eta_mid, eta_end), each (K, 4): η at the start, middle and end of every tick
        (the RK4 stage times). Before the first tick the rotors hold the first command.
    """
    k = thrust_cmd.shape[0]
    whole, frac = split_delay(mixer_delay / dt)
    ticks = jnp.arange(k)
    # The command in effect after this tick's switch was sent `whole` ticks ago; before the
    # switch, the one sent a tick earlier (closed_loop's u_start / u_delayed).
    u_end = thrust_cmd[jnp.clip(ticks - whole, 0, k - 1)]
    u_start = thrust_cmd[jnp.clip(ticks - whole - 1, 0, k - 1)]
    switch_at = frac * dt
    mid = switch_decays(motor_gain, 0.5 * dt, switch_at)
    end = switch_decays(motor_gain, dt, switch_at)
    # η_{k+1} = a·η_k + b_k with a = e^{-λ dt} (the product of the two pieces' decays).
    a = end[0] * end[1]
    b = switched_motor_response(jnp.zeros_like(u_end), u_start, u_end, end)
    coeff = jnp.broadcast_to(a, b.shape)
    a_acc, b_acc = jax.lax.associative_scan(_affine_compose, (coeff, b))
    eta_end = a_acc * u_start[:1] + b_acc
    eta_start = jnp.concatenate([u_start[:1], eta_end[:-1]])
    eta_mid = switched_motor_response(eta_start, u_start, u_end, mid)
    return eta_start, eta_mid, eta_end


def window_rates(vehicle: Vehicle, omega0, quat0, eta_start, eta_mid, eta_end, dt,
                 torque_extra=None):
    """Body rates along one window from the measured ω0, q0: (S + 1, 3) at ticks 0..S.

    eta_*: (S, 4) rotor thrusts at each tick's RK4 stage times; torque_extra: (3,) a body
    torque (N·m) held over the window, beside the rotors' (5.5)."""
    zero = jnp.zeros_like(omega0)
    state = RigidBodyState(pos=zero, vel=zero, quat=quat0, omega_b=omega0)
    extra = zero if torque_extra is None else torque_extra

    def step(body, etas):
        def wrench_at(stage):
            w = wrench_from_thrusts(vehicle, etas[stage])
            return w[0], w[1:] + extra
        body = rk4_step(vehicle, body, wrench_at, dt)
        return body, body.omega_b

    _, omegas = jax.lax.scan(step, state, (eta_start, eta_mid, eta_end))
    return jnp.concatenate([omega0[None], omegas])


@dataclasses.dataclass(frozen=True)
class LogWindows:
    """One log on the physics grid, cut into windows (NumPy arrays; stacked over logs they get a
    leading axis). Padded windows and samples have mask 0.

    Attributes:
        command: (K, 4) logged commands in dcjax rotor order, linear between samples.
        vbat: (K,) battery voltage, V.
        start: (W,) grid tick of each window's first sample.
        offset: (W, S) grid ticks of each window's samples after its start (0 = the start).
        time: (W, S) s of each sample after its window's start.
        omega0: (W, 3) measured body rates at each start; quat0: (W, 4) measured attitude.
        vel_b0: (W, 3) the velocity at each start in the body frame, m/s.
        acc_xy0: (W, 2) the accelerometer's body x, y at each start, m/s² (the drag's force per
            mass, `fit.drag_estimate`).
        omega_hist: (W, P, 3) the true body rates at the P ticks up to each start (oldest first;
            the last is a window's initial state): the measured rates one gyro-filter group
            delay later (P = 1 and omega_hist = omega0 without a gyro filter).
        gyro: (W, S, 3) and acc_z: (W, S) the measurements at each sample.
        mask: (W, S) 1 for a real sample after the start, else 0.
        command_shift: () s the commands were moved later (`command_shift`).
    """

    command: np.ndarray
    vbat: np.ndarray
    start: np.ndarray
    offset: np.ndarray
    time: np.ndarray
    omega0: np.ndarray
    quat0: np.ndarray
    vel_b0: np.ndarray
    acc_xy0: np.ndarray
    omega_hist: np.ndarray
    gyro: np.ndarray
    acc_z: np.ndarray
    mask: np.ndarray
    command_shift: np.ndarray


jax.tree_util.register_dataclass(
    LogWindows, data_fields=[f.name for f in dataclasses.fields(LogWindows)], meta_fields=[])


@dataclasses.dataclass(frozen=True)
class WindowSpec:
    """How a log is cut: window and stride lengths (s), the physics step (s), the height above
    the log's first row (on the ground) that counts as airborne (m; on the ground the
    accelerometer reads the ground's push, not the thrust), and the seconds skipped after
    climbing through it (the take-off transient)."""

    window: float = 0.2
    stride: float = 0.2
    dt: float = 1e-3
    min_altitude: float = 0.2
    skip: float = 1.0
    command_hold: float = 0.0
    gyro_lowpass_hz: float = 0.0
    acc_lowpass_hz: float = 0.0

    def gyro_taps(self) -> np.ndarray:
        return lowpass_taps(self.gyro_lowpass_hz, self.dt)

    def acc_taps(self) -> np.ndarray:
        return lowpass_taps(self.acc_lowpass_hz, self.dt)


def command_shift(spec: WindowSpec, sample_interval: float = float("inf")) -> float:
    """How far (s) the logged commands are moved later on the physics grid.

    A logged sample is the command the mixer holds for `command_hold` (1/mixer_hz) from its
    time stamp, or until the next sample when the log is faster than the mixer (a 1 kHz log of
    a 500 Hz mixer records each held command twice), so its value is centred half that hold
    after it; on the grid it is held for one dt, centred dt/2 after. Without the shift the
    model's command leads by (hold − dt)/2 (0.5 ms for a 100 Hz log of the Crazyflie's 500 Hz
    mixer on a 1 ms grid) and the fitted Δ_η absorbs it: measured on synthetic logs, +0.35 to
    +1.03 ms of bias at 100 Hz, and −0.4 to −0.7 ms at 1 kHz had the shift ignored the
    sample interval (docs/model.md §8)."""
    held = min(spec.command_hold, sample_interval)
    return max(0.5 * (held - spec.dt), 0.0)


def airborne_rows(log: FlightLog, spec: WindowSpec) -> tuple[int, int]:
    """(first, stop) rows of the longest airborne run inside the flight segment, less `skip`."""
    first, stop = log.flight
    if log.pos is None:          # no position: the whole motors-on segment is the flight
        up = np.ones(stop - first, bool)
    else:
        up = log.pos[first:stop, 2] >= log.pos[0, 2] + spec.min_altitude
    if not np.any(up):
        raise DcjaxError(f"flight log {log.path!r}: the vehicle never climbs {spec.min_altitude:g} m "
                         f"above its first row's height (column pz), so no sample is airborne")
    a, b = longest_run(up)
    a = first + a
    b = first + b
    a = int(np.searchsorted(log.t, log.t[a] + spec.skip))
    if b - a < 2:
        raise DcjaxError(f"flight log {log.path!r}: under {spec.skip:g} s of airborne flight")
    return a, b


def cut_windows(log: FlightLog, spec: WindowSpec, motor_order,
                vbat_ref: float = DEFAULT_VBAT_REF) -> LogWindows:
    """A log on the physics grid (from its flight segment's first row) and its windows.

    A log without battery voltage is read at `vbat_ref` (no voltage compensation); without
    position or attitude each window starts at rest in the body frame (the flapping moment,
    which needs the body velocity, is then zero) and level (only the rates are integrated)."""
    first = log.flight[0]
    a, b = airborne_rows(log, spec)
    t0 = log.t[first]
    k = int(np.floor((log.t[b - 1] - t0) / spec.dt)) + 1
    grid = t0 + spec.dt * np.arange(k)
    order = [i - 1 for i in motor_order]
    shift = command_shift(spec, float(np.median(np.diff(log.t))))
    shifted = grid - shift
    command = np.stack([np.interp(shifted, log.t, log.motors[:, j]) for j in order], axis=-1)
    vbat = (np.full(grid.shape, vbat_ref) if log.vbat is None
            else np.interp(grid, log.t, log.vbat))
    starts, rows = [], []
    t = log.t[a]
    while t + spec.window <= log.t[b - 1] + 1e-9:
        r0 = int(np.searchsorted(log.t, t - 1e-9))
        r1 = int(np.searchsorted(log.t, log.t[r0] + spec.window + 1e-9))
        if r1 - r0 >= 2:
            starts.append(r0)
            rows.append(np.arange(r0, r1))
        t += spec.stride
    if not starts:
        raise DcjaxError(f"flight log {log.path!r}: its airborne flight is shorter than one "
                         f"{spec.window:g} s window")
    n_s = max(len(r) for r in rows)
    n_w = len(starts)
    offset = np.zeros((n_w, n_s), np.int64)
    time = np.zeros((n_w, n_s))
    gyro = np.zeros((n_w, n_s, 3))
    acc_z = np.zeros((n_w, n_s))
    mask = np.zeros((n_w, n_s))
    start = np.array([int(round((log.t[r] - t0) / spec.dt)) for r in starts])
    taps = spec.gyro_taps()
    lag = group_delay(taps, spec.dt)
    hist_t = log.t[starts][:, None] + lag - spec.dt * np.arange(taps.size - 1, -1, -1)
    omega_hist = np.stack([np.interp(hist_t, log.t, log.gyro_b[:, i]) for i in range(3)], axis=-1)
    if log.pos is None or log.quat is None:
        vel_b0 = np.zeros((len(starts), 3))
        quat0 = np.tile([1.0, 0.0, 0.0, 0.0], (len(starts), 1))
    else:
        vel_world = np.gradient(log.pos, log.t, axis=0)[starts]
        quat0 = log.quat[starts]
        rot = np.asarray(jax.vmap(quat_to_rotation)(jnp.asarray(quat0)))  # body → world
        vel_b0 = np.einsum("wji,wj->wi", rot, vel_world)
    for w, r in enumerate(rows):
        n = len(r)
        time[w, :n] = log.t[r] - log.t[r[0]]
        offset[w, :n] = np.round(time[w, :n] / spec.dt).astype(np.int64)
        gyro[w, :n] = log.gyro_b[r]
        acc_z[w, :n] = log.acc_b[r, 2]
        mask[w, 1:n] = 1.0
    return LogWindows(command=command, vbat=vbat, start=start, offset=offset, time=time,
                      omega0=log.gyro_b[starts], quat0=quat0, vel_b0=vel_b0,
                      acc_xy0=log.acc_b[starts, :2],
                      omega_hist=omega_hist,
                      gyro=gyro, acc_z=acc_z, mask=mask, command_shift=np.asarray(shift))


def window_steps(windows: LogWindows) -> int:
    """Physics ticks each window integrates (its last sample's offset, over all windows)."""
    return int(np.max(windows.offset))


def stack_windows(items: list[LogWindows]) -> LogWindows:
    """Logs padded to common shapes (grid, windows, samples) and stacked on a leading axis.

    A padded grid repeats the last command; padded windows start at tick 0 with mask 0."""
    k = max(w.command.shape[0] for w in items)
    n_w = max(w.start.shape[0] for w in items)
    n_s = max(w.offset.shape[1] for w in items)

    def pad(x, shape, edge=False):
        widths = [(0, s - d) for s, d in zip(shape, x.shape)]
        return np.pad(x, widths, mode="edge" if edge else "constant")

    out = []
    for w in items:
        quat0 = pad(w.quat0, (n_w, 4))
        quat0[w.quat0.shape[0]:, 0] = 1.0
        out.append(LogWindows(
            command=pad(w.command, (k, 4), edge=True), vbat=pad(w.vbat, (k,), edge=True),
            start=pad(w.start, (n_w,)), offset=pad(w.offset, (n_w, n_s)),
            time=pad(w.time, (n_w, n_s)), omega0=pad(w.omega0, (n_w, 3)), quat0=quat0,
            vel_b0=pad(w.vel_b0, (n_w, 3)), acc_xy0=pad(w.acc_xy0, (n_w, 2)),
            omega_hist=pad(w.omega_hist, (n_w,) + w.omega_hist.shape[1:]),
            gyro=pad(w.gyro, (n_w, n_s, 3)), acc_z=pad(w.acc_z, (n_w, n_s)),
            mask=pad(w.mask, (n_w, n_s)), command_shift=w.command_shift))
    return jax.tree.map(lambda *xs: np.stack(xs), *out)


@dataclasses.dataclass(frozen=True)
class CommandMap:
    """Static: the command map's coefficients, its reference voltage (None: no voltage term)."""

    coefficients: tuple
    vbat_ref: float | None
    full_scale: float


def predict(vehicle: Vehicle, thrust_scale, cmap: CommandMap, data: LogWindows,
            spec: WindowSpec, steps: int, flapping_moment=0.0):
    """Predicted body rates (W, S, 3) and specific force z (W, S) at one log's samples, as the
    (filtered, when spec has sensor filters) IMU reads them; flapping_moment: c, N·m/(m/s)."""
    dt = spec.dt
    thrust_cmd = rotor_thrust(data.command, data.vbat, cmap.coefficients, cmap.vbat_ref,
                              thrust_scale)
    eta_start, eta_mid, eta_end = actuator_thrusts(thrust_cmd, vehicle.mixer_delay,
                                                   vehicle.motor_gain, dt)
    ticks = data.start[:, None] + jnp.arange(steps)[None, :]
    ticks = jnp.clip(ticks, 0, thrust_cmd.shape[0] - 1)
    gyro_taps = spec.gyro_taps()
    torques = flapping_torque(flapping_moment, data.vel_b0)
    omegas = jax.vmap(lambda hist, q0, idx, torque: causal_filter(
        window_rates(vehicle, hist[-1], q0, eta_start[idx], eta_mid[idx], eta_end[idx], dt,
                     torque), gyro_taps, hist[:-1]))(data.omega_hist, data.quat0, ticks, torques)
    gyro = jnp.take_along_axis(omegas, data.offset[..., None], axis=1)
    # the specific force along the whole log (it needs no window: T/m has no state to drift),
    # filtered from a start at rest on its first value
    acc_taps = spec.acc_taps()
    acc_grid = jnp.sum(eta_start, axis=-1) / vehicle.mass
    acc_grid = causal_filter(acc_grid, acc_taps, jnp.full(acc_taps.size - 1, acc_grid[0]))
    sample_ticks = jnp.clip(data.start[:, None] + data.offset, 0, thrust_cmd.shape[0] - 1)
    return gyro, acc_grid[sample_ticks]


def profiled_bias(gyro, data: LogWindows):
    """The constant angular-acceleration bias β (3,) rad/s² that best explains a log's rate
    residuals when β·t (t from each window's start) is added to predicted rates `gyro`
    (W, S, 3): the least-squares value Σ r·t / Σ t² over the masked samples."""
    m = data.mask
    t = data.time
    r = data.gyro - gyro
    return jnp.sum(m[..., None] * r * t[..., None], axis=(0, 1)) / jnp.maximum(
        jnp.sum(m * t * t), 1e-12)


def with_bias(gyro, beta, data: LogWindows):
    """Predicted rates with the bias β·t added: what the loss compares with the gyro."""
    return gyro + beta * data.time[..., None]


def residual_sums(vehicle: Vehicle, thrust_scale, cmap: CommandMap, data: LogWindows,
                  spec: WindowSpec, steps: int, flapping_moment=0.0, beta=None):
    """Per channel (gyro x, y, z, acc z): the sum of squared residuals over the log's masked
    samples, after profiling out a constant angular-acceleration bias per axis; the count; and
    the bias.

    The bias β (rad/s², per axis) adds β·t to a window's rates (t from its start); its
    least-squares value (`profiled_bias`) is computed here, so it is never a free parameter.
    beta (3,): use this bias instead (e.g. one carried over from other logs)."""
    gyro, acc_z = predict(vehicle, thrust_scale, cmap, data, spec, steps, flapping_moment)
    m = data.mask
    beta = profiled_bias(gyro, data) if beta is None else beta
    r = data.gyro - with_bias(gyro, beta, data)
    sq_gyro = jnp.sum(m[..., None] * r * r, axis=(0, 1))
    sq_acc = jnp.sum(m * (data.acc_z - acc_z) ** 2)
    return jnp.concatenate([sq_gyro, sq_acc[None]]), jnp.sum(m), beta
