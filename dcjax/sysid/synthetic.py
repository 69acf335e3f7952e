"""Synthetic flight logs with a known plant, for checking `dcjax identify` (docs/model.md §8).

dcjax's own closed loop flies the plant (its Δ_η, λ_η and the command map's scale are the
truth). The log records what a Crazyflie log does, degraded the way a real one is: the mixer's
command (before Δ_η) turned into 16-bit PWM through the inverse command map at the battery
voltage and rounded to whole counts; gyro and accelerometer low-passed as the firmware does
(optional) and with white noise; samples at 100 Hz with timestamp jitter. A smooth reference
flown without disturbances excites too little to separate a dead time from a lag, so a
band-limited random signal is added at the mixer, as a system-identification flight injects
one.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from dcjax.model.controllers import controller, known_compensation
from dcjax.model.rotation import quat_to_rotation
from dcjax.model.trajectory import Trajectory, figure_eight
from dcjax.model.vehicle import GRAVITY, Vehicle
from dcjax.sim import runner
from dcjax.sim.clock import SimConfig, capacities_for
from dcjax.sysid.flightlog import FlightLog
from dcjax.sysid.shooting import (
    COMMAND_MAPS,
    DEFAULT_VBAT_REF,
    NANOBENCH_MOTOR_ORDER,
    butterworth2,
    command_for_thrust,
)


def band_limited_noise(rng: np.random.Generator, n: int, width: int, dt: float, cutoff_hz: float):
    """(n, width) Gaussian noise through a first-order low-pass at cutoff_hz, unit std."""
    a = np.exp(-2.0 * np.pi * cutoff_hz * dt)
    white = rng.standard_normal((n, width))
    out = np.empty_like(white)
    state = white[0]
    for k in range(n):
        state = a * state + np.sqrt(1.0 - a * a) * white[k]
        out[k] = state
    return out


def firmware_lowpass(x: np.ndarray, cutoff_hz: float, dt: float) -> np.ndarray:
    """x (T, ...) through `butterworth2` run sample by sample, as a flight controller runs it,
    from rest on x[0] (0 Hz: x unchanged)."""
    if cutoff_hz == 0.0:
        return x
    b, (a1, a2) = butterworth2(cutoff_hz, dt)
    out = np.empty_like(x)
    x1 = x2 = y1 = y2 = x[0]
    for n in range(x.shape[0]):
        y = b[0] * x[n] + b[1] * x1 + b[2] * x2 - a1 * y1 - a2 * y2
        x2, x1, y2, y1 = x1, x[n], y1, y
        out[n] = y
    return out


def synthetic_log(vehicle: Vehicle, *, thrust_scale: float, seed: int = 0,
                  traj: Trajectory | None = None, controller_name: str = "comb_dc",
                  duration: float = 20.0, excitation: float = 0.1, excitation_hz: float = 15.0,
                  gyro_noise: float = 0.02, acc_noise: float = 0.05, jitter: float = 1e-3,
                  gyro_lowpass_hz: float = 0.0, acc_lowpass_hz: float = 0.0,
                  vbat: tuple[float, float] = (4.0, 3.6), rate_hz: float = 100.0,
                  ground_s: float = 0.5, command_map: str = "forster2015",
                  vbat_ref: float = DEFAULT_VBAT_REF, motor_order=NANOBENCH_MOTOR_ORDER,
                  max_mixer_delay: float = 0.025, path: str = "synthetic") -> FlightLog:
    """A `FlightLog` of `vehicle` flying `traj` (default: the figure-∞) under `controller_name`
    with its compensation set to the true plant.

    Args:
        vehicle: the true plant (float64); its mixer_delay and motor_gain are the truth.
        thrust_scale: the true scale of the command map (thrust = scale · map(command)).
        excitation: std of the injected rotor-thrust signal, as a fraction of hover thrust.
        excitation_hz: its bandwidth (first-order low-pass), Hz.
        gyro_noise, acc_noise: white-noise std, rad/s and m/s².
        gyro_lowpass_hz, acc_lowpass_hz: the firmware's IMU low-pass cut-offs (0: none), run
            on the physics grid before sampling (the Crazyflie's: 80 and 30 Hz).
        jitter: std of the timestamp error, s (a sample keeps its true value and time order).
        vbat: battery voltage at the start and end of the flight, V (linear in between).
        ground_s: seconds of rows on the ground (motors off, z = 0) before the flight.
        max_mixer_delay: the Δ_η ring buffer's reach, s (one compiled program for all plants
            up to it).
    """
    rng = np.random.default_rng(seed)
    traj = figure_eight(dtype=jnp.float64) if traj is None else traj
    config = capacities_for(vehicle, SimConfig(duration=duration, dtype="float64"),
                            float(vehicle.position_delay),
                            max(max_mixer_delay, float(vehicle.mixer_delay)))
    # compensating with the true plant: Casc. PID diverges at Δ_η = 20 ms, 1/λ_η = 80 ms
    ctrl = known_compensation(controller(controller_name, vehicle), vehicle)
    mixer_ticks = int(round(duration * vehicle.mixer_hz))
    hover = float(vehicle.mass) * GRAVITY / 4.0
    signal = excitation * hover * band_limited_noise(rng, mixer_ticks, 4, 1.0 / vehicle.mixer_hz,
                                                     excitation_hz)
    metrics, trace = runner.single_rollout_program(True)(
        vehicle, ctrl, traj, config=config, excitation=jnp.asarray(signal))
    if bool(metrics.diverged):
        raise ValueError(f"the synthetic flight diverged (Δ_η = {float(vehicle.mixer_delay):g} s, "
                         f"λ_η = {float(vehicle.motor_gain):g} 1/s): pick a gentler plant")
    tr = jax.tree.map(np.asarray, trace)
    every = int(round(1.0 / (rate_hz * config.dt)))
    idx = np.arange(every - 1, tr.t.shape[0], every)
    n = idx.size
    t_true = tr.t[idx]
    volts = np.linspace(vbat[0], vbat[1], n)
    coeffs = COMMAND_MAPS[command_map]["coefficients"]
    # A logger reading the motor variable at t = (i + 1)·dt sees the command the mixer has just
    # set for step i + 1 (the loop runs the mixer before the physics at an instant).
    sent = tr.command[np.minimum(idx + 1, tr.t.shape[0] - 1)]
    pwm_rotors = command_for_thrust(sent, volts, coeffs, vbat_ref, thrust_scale)
    pwm = np.empty_like(pwm_rotors)
    for rotor, column in enumerate(motor_order):     # log column of each dcjax rotor
        pwm[:, column - 1] = pwm_rotors[:, rotor]
    pwm = np.clip(np.round(pwm), 1.0, 65535.0)
    # the accelerometer reads the thrust (body z) and the drag −c·v, rotated into the body
    rot = np.asarray(jax.vmap(quat_to_rotation)(jnp.asarray(tr.quat)))    # body → world
    drag_b = np.einsum("nji,nj->ni", rot, -float(vehicle.drag_coeff) * tr.vel)
    specific = drag_b / float(vehicle.mass)
    specific[:, 2] += tr.eta.sum(axis=1) / float(vehicle.mass)
    acc = firmware_lowpass(specific, acc_lowpass_hz, config.dt)[idx]
    acc += acc_noise * rng.standard_normal((n, 3))
    rates = firmware_lowpass(tr.omega_b, gyro_lowpass_hz, config.dt)
    gyro = rates[idx] + gyro_noise * rng.standard_normal((n, 3))
    t_log = t_true + jitter * np.clip(rng.standard_normal(n), -3.0, 3.0)

    # rows on the ground before take-off: motors off, level, at z = 0
    g = int(round(ground_s * rate_hz))
    t_ground = t_true[0] - (np.arange(g, 0, -1)) / rate_hz
    ground_acc = np.tile([0.0, 0.0, GRAVITY], (g, 1))
    quat_ground = np.tile([1.0, 0.0, 0.0, 0.0], (g, 1))
    pos_ground = np.zeros((g, 3))
    pos_ground[:, :2] = tr.pos[idx[0], :2]
    t_all = np.concatenate([t_ground, t_log])
    return FlightLog(path=path, t=t_all - t_all[0],
                     gyro_b=np.concatenate([np.zeros((g, 3)), gyro]),
                     acc_b=np.concatenate([ground_acc, acc]),
                     motors=np.concatenate([np.zeros((g, 4)), pwm]),
                     vbat=np.concatenate([np.full(g, vbat[0]), volts]),
                     quat=np.concatenate([quat_ground, tr.quat[idx]]),
                     pos=np.concatenate([pos_ground, tr.pos[idx]]),
                     flight=(g, g + n))


# the micro-SD deck's noise, measured on the shared 1 kHz logs (std of the second difference
# / √6, upper end over logs and axes: gyro 0.002-0.016 rad/s, acc 0.012-0.034 m/s²)
MICRO_SD_GYRO_NOISE, MICRO_SD_ACC_NOISE = 0.01, 0.03


def micro_sd_log(vehicle: Vehicle, *, thrust_scale: float, seed: int = 0,
                 duration: float = 12.0, path: str = "synthetic") -> FlightLog:
    """A `synthetic_log` as the Crazyflie micro-SD deck logs it: 1 kHz, gyro and accelerometer
    through the firmware's 80 / 30 Hz low-pass filters with the deck's noise, whole PWM counts,
    and IMU and motors only (no pose, attitude or battery voltage; the battery held at the
    reference voltage, as the identification then reads it). Only the flight is kept."""
    log = synthetic_log(vehicle, thrust_scale=thrust_scale, seed=seed, duration=duration,
                        rate_hz=1000.0, jitter=0.0, gyro_noise=MICRO_SD_GYRO_NOISE,
                        acc_noise=MICRO_SD_ACC_NOISE, gyro_lowpass_hz=80.0, acc_lowpass_hz=30.0,
                        vbat=(DEFAULT_VBAT_REF, DEFAULT_VBAT_REF), path=path)
    a, b = log.flight
    flown = {k: getattr(log, k)[a:b] for k in ("gyro_b", "acc_b", "motors")}
    return dataclasses.replace(log, t=log.t[a:b] - log.t[a], **flown, vbat=None, quat=None,
                               pos=None, flight=(0, b - a))


def write_replay_log(path: str, vehicle: Vehicle, ctrl, track, trace, config: SimConfig,
                     ground_s: float = 0.5, vbat: float = DEFAULT_VBAT_REF) -> None:
    """A flight of a firmware controller (`crazyflie_pid` or `crazyflie_mellinger`; its
    `SetpointTrack` and trace) written as a NanoBench CSV at the track's sample times, after
    `ground_s` of rows on the ground with the motors off: the state, the setpoint, the motor PWM
    and the PID position loop's commands as the firmware would log them (under the Mellinger
    controller the PID's log group stays at 0, frozen, as the firmware leaves it), the onboard
    estimate the truth plus the track's `estimate_error` (what the loop flew on). For round trips
    through `dcjax replay`."""
    import csv

    from dcjax.model.crazyflie_mellinger import CrazyflieMellinger
    from dcjax.model.crazyflie_pid import euler_degrees
    from dcjax.sim.firmware_trace import held, position_commands, simulated_pwm
    from dcjax.sysid.flightlog import NANOBENCH
    from dcjax.sysid.replaylog import (
        COMMANDS,
        ESTIMATE,
        ESTIMATE_VELOCITY,
        ESTIMATE_YAW,
        SETPOINT,
        SETPOINT_YAW,
        VELOCITY,
    )

    tr = jax.tree.map(np.asarray, trace)
    times = np.asarray(track.times)
    n = times.shape[0]
    dt = config.dt

    def state_at(values, start):
        """values after each physics step, read at the sample times (the start at t = 0)."""
        idx = np.rint(times / dt).astype(int) - 1
        out = values[np.maximum(idx, 0)]
        return np.where((idx < 0)[:, None], np.asarray(start)[None], out)

    pos, vel = state_at(tr.pos, track.start_pos), state_at(tr.vel, track.start_vel)
    error = np.asarray(track.estimate_error)
    quat, omega = state_at(tr.quat, track.start_quat), state_at(tr.omega_b, track.start_omega)
    pwm = simulated_pwm(vehicle, ctrl, state_at(tr.command, tr.command[0]))
    if isinstance(ctrl, CrazyflieMellinger):
        cmd = np.zeros((n, 3))
    else:
        tick_t, commands = position_commands(vehicle, ctrl, track, trace, config)
        cmd = held(tick_t, commands, times)
    g = int(round(ground_s * 100.0))
    rows = []
    for k in range(-g, n):
        ground = k < 0
        i = max(k, 0)
        t = ground_s + times[i] if not ground else ground_s + k * 0.01
        p = np.array([pos[0, 0], pos[0, 1], 0.0]) if ground else pos[i]
        q = np.array([1.0, 0.0, 0.0, 0.0]) if ground else quat[i]
        v = np.zeros(3) if ground else vel[i]
        w = np.zeros(3) if ground else omega[i]
        m = np.zeros(4) if ground else pwm[i]
        sp = np.array([p[0], p[1], 0.0]) if ground else np.asarray(track.pos)[i]
        yaw = 0.0 if ground else float(np.asarray(track.yaw)[i])
        c = np.zeros(3) if ground else cmd[i]
        rpy = euler_degrees(jax.numpy.asarray(q))
        row = {"t": t, "px": p[0], "py": p[1], "pz": p[2], "qx": q[1], "qy": q[2], "qz": q[3],
               "qw": q[0], "roll": float(rpy[0]), "pitch": float(rpy[1]), "yaw": float(rpy[2]),
               **dict(zip(VELOCITY, v)), **dict(zip(NANOBENCH["gyro"], w)),
               **dict(zip(NANOBENCH["acc"], (0.0, 0.0, 1.0))),
               **dict(zip(NANOBENCH["motors"], m)),
               **dict(zip(ESTIMATE, p + (0.0 if ground else error[i, :3]))),
               **dict(zip(ESTIMATE_VELOCITY, v + (0.0 if ground else error[i, 3:]))),
               ESTIMATE_YAW: float(rpy[2]),
               **dict(zip(SETPOINT, sp)), SETPOINT_YAW: np.degrees(yaw),
               **dict(zip(COMMANDS, c)), "pwr_pm_vbat": vbat}
        rows.append(row)
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        for row in rows:
            writer.writerow({k: repr(float(x)) for k, x in row.items()})
