"""What the Crazyflie firmware's loops commanded along a simulated flight, in its own units:
the motor PWM and the position loop's attitude and thrust commands, recomputed from a trace
(the loops are deterministic), as a flight log records them (docs/replay.md)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from dcjax.model import crazyflie_pid as fw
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
    simulated flight, recomputed from the trace (the loop is deterministic), and the tick times."""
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

    def step(state, inputs):
        sp, p, v, q = inputs
        out, state = fw.position_velocity(ctrl, sp, p, v, fw.euler_degrees(q)[2], state,
                                          vehicle.position_hz)
        return state, out

    _, outs = jax.lax.scan(step, fw.initial_position_state(ctrl, fw.hover_counts(vehicle, ctrl)),
                           tuple(jnp.asarray(x) for x in (setpoint, pos, vel, quat)))
    return t, np.asarray(outs)
