"""The Crazyflie firmware's loops recomputed (they are deterministic), in its own units: what they
commanded along a simulated flight (the motor PWM, the PID position loop's attitude and thrust
commands), as a flight log records them, and the controllers' memory at a logged segment's
start, from the log's history (docs/replay.md)."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from dcjax.model import crazyflie_mellinger as mel
from dcjax.model import crazyflie_pid as fw
from dcjax.model.firmware_leads import led_measurement
from dcjax.model.pwm import COMMAND_MAPS, DEFAULT_VBAT_REF, command_for_thrust
from dcjax.model.trajectory import HELD_TOL_S, SetpointTrack
from dcjax.model.vehicle import Vehicle
from dcjax.sim.clock import SimConfig, loop_structure


def held(times, values, at):
    """values (sampled at increasing times) held from sample to sample, read at `at` (with the
    tolerance of `trajectory.held_index`)."""
    i = np.clip(np.searchsorted(times, np.asarray(at) + HELD_TOL_S, side="right") - 1, 0,
                len(times) - 1)
    return values[i]


def sample_weights(dt: float, steps: int, t):
    """Where log sample times t (s from the start) fall in a trace sampled after every physics
    step (at dt, 2dt, ..., steps·dt): the index of the step before each and the weight of the
    one after, linear as `np.interp` (held at the trace's ends). positions[i]·(1 − w) +
    positions[i + 1]·w is the trace at t."""
    x = np.asarray(t, np.float64) / dt - 1.0          # fractional trace row of each time
    x = np.clip(x, 0.0, steps - 1.0)
    i = np.minimum(np.floor(x).astype(np.int64), steps - 2)
    return i, x - i


def at_samples(values, index, weight):
    """A trace's values at the samples of `sample_weights` (NumPy or JAX arrays)."""
    return values[index] * (1.0 - weight)[:, None] + values[index + 1] * weight[:, None]


def simulated_pwm(vehicle: Vehicle, ctrl, thrusts):
    """PWM M1..M4 of rotor thrust commands (dcjax rotor order), the inverse of
    `crazyflie_pid.pwm_rotor_thrusts`."""
    coeffs = COMMAND_MAPS["forster2015"]["coefficients"]
    scale = float(fw.pwm_thrust_scale(vehicle))
    motors = np.asarray(thrusts)[:, list(fw.ROTOR_OF_MOTOR)]   # ROTOR_OF_MOTOR is its own inverse
    pwm = command_for_thrust(motors, np.full(len(motors), float(ctrl.vbat)), coeffs,
                             DEFAULT_VBAT_REF, scale)
    return np.where(motors > 0, pwm, 0.0)


def position_commands(vehicle: Vehicle, ctrl, track: SetpointTrack, trace, config: SimConfig):
    """The position loop's (roll°, legacy pitch°, thrust counts) at each of its ticks along the
    simulated flight, recomputed from the trace (the loop is deterministic, its position lead
    too), and the tick times."""
    loops = loop_structure(vehicle, config)
    every = loops.steps_per_position
    ticks = loops.position_ticks
    idx = np.arange(ticks) * every - 1        # trace row of the state at each tick (−1: start)
    pos = np.where(idx[:, None] >= 0, np.asarray(trace.pos)[np.maximum(idx, 0)],
                   np.asarray(track.start_pos))
    vel = np.where(idx[:, None] >= 0, np.asarray(trace.vel)[np.maximum(idx, 0)],
                   np.asarray(track.start_vel))
    quat = np.where(idx[:, None] >= 0, np.asarray(trace.quat)[np.maximum(idx, 0)],
                    np.asarray(track.start_quat))
    t = np.arange(ticks) * loops.dt_position
    setpoint = held(np.asarray(track.times), np.asarray(track.pos), t)
    error = held(np.asarray(track.times), np.asarray(track.estimate_error), t)
    pos, vel = pos + error[:, :3], vel + error[:, 3:]      # what the loop saw (closed_loop)
    prev_vel = np.concatenate([vel[:1], vel[:-1]])
    pos, vel = (np.asarray(x) for x in led_measurement(pos, vel, prev_vel,
                                                       float(ctrl.position_lead),
                                                       loops.dt_position))

    def step(state, inputs):
        sp, p, v, q = inputs
        out, state = fw.position_velocity(ctrl, sp, p, v, fw.euler_degrees(q)[2], state,
                                          vehicle.position_hz)
        return state, out

    start = fw.initial_position_state(ctrl, fw.hover_counts(vehicle, ctrl),
                                      track.start_position_integral)
    _, outs = jax.lax.scan(step, start, tuple(jnp.asarray(x) for x in (setpoint, pos, vel, quat)))
    return t, np.asarray(outs)


def logged_position_loops(ctrl, histories, untils, rate_hz: float):
    """The position loop flown on logs' histories (`replaylog.LoopHistory`, one per flight):
    from its reset (every PID at 0, as controller_pid.c leaves them at a thrust command of 0) at
    its ticks from each history's first row to its `until` (s, the segment's start), on the
    logged onboard estimate and setpoint held from row to row. All flights run in one batch,
    the shorter ones first fed ticks without error (setpoint = estimate, at rest), which keep a
    reset loop reset. Returns per flight: the loop's state at `until` (`PositionLoopState`), the
    tick times and the loop's (roll°, legacy pitch°, thrust counts) there."""
    ticks = [h.t[0] + np.arange(0.0, u - h.t[0] - 1e-9, 1.0 / rate_hz) if h.t.shape[0]
             else np.zeros(0) for h, u in zip(histories, untils)]
    length = max(max(len(t) for t in ticks), 1)

    def padded(h, t):
        rows = [held(h.t, x, t) for x in (h.setpoint, h.estimate, h.estimate_vel,
                                          h.estimate_yaw)]
        pad = length - len(t)
        return [np.concatenate([np.zeros((pad,) + x.shape[1:]), x]) for x in rows]

    inputs = [np.stack(x) for x in zip(*(padded(h, t) for h, t in zip(histories, ticks)))]
    dtype = ctrl.thrust_base.dtype
    states, outs = _position_loops(ctrl, *(jnp.asarray(x, dtype) for x in inputs),
                                   rate_hz=rate_hz)
    return [(jax.tree.map(lambda x, i=i: x[i], states), t, np.asarray(outs[i, length - len(t):]))
            for i, t in enumerate(ticks)]


@functools.partial(jax.jit, static_argnames="rate_hz")
def _position_loops(ctrl, setpoint, pos, vel, yaw, rate_hz):
    dtype = ctrl.thrust_base.dtype
    zero = fw.PositionLoopState(pos=fw.pid_zero(3, dtype), vel=fw.pid_zero(3, dtype))

    def flight(sp, p, v, y):
        def step(state, x):
            out, state = fw.position_velocity(ctrl, *x, state, rate_hz)
            return state, out
        return jax.lax.scan(step, zero, (sp, p, v, y))

    return jax.vmap(flight)(setpoint, pos, vel, yaw)


def logged_mellinger_integrals(ctrl, histories, untils, rate_hz: float):
    """The Mellinger controller's position integrals (m·s, world, (3,) per flight) at each
    `until` (s, a segment's start), from its reset at each history's first row: ∫(setpoint −
    estimate) at its ticks (`rate_hz`, the attitude rate it runs at), on the logged setpoint and
    onboard estimate held from row to row, clamped at every tick as the firmware clamps them
    (`crazyflie_mellinger.integrate_position_error`). All flights in one batch; a shorter history is
    padded at its front with ticks without error."""
    ticks = [h.t[0] + np.arange(0.0, u - h.t[0] - 1e-9, 1.0 / rate_hz) if h.t.shape[0]
             else np.zeros(0) for h, u in zip(histories, untils)]
    length = max(max(len(t) for t in ticks), 1)
    errors = np.stack([np.concatenate([np.zeros((length - len(t), 3)),
                                       held(h.t, h.setpoint - h.estimate, t)])
                       for h, t in zip(histories, ticks)])
    return np.asarray(_mellinger_integrals(ctrl, jnp.asarray(errors, ctrl.mass.dtype),
                                           rate_hz=rate_hz))


@functools.partial(jax.jit, static_argnames="rate_hz")
def _mellinger_integrals(ctrl, errors, rate_hz):
    def step(integral, error):
        return mel.integrate_position_error(ctrl, integral, error, 1.0 / rate_hz), None

    return jax.vmap(lambda e: jax.lax.scan(step, jnp.zeros(3, errors.dtype), e)[0])(errors)
