"""The rate (angular-velocity) loop: body torque from (5.8)+(5.10) with (5.12), or (5.19).

Runs at the mixer rate. One law covers both: the flatness terms are scaled by
ctrl.use_flatness, and the I and D gains of (5.19) are zero for the flatness controllers.
"""

from __future__ import annotations

import dataclasses

import jax
from dcjax import lanes
from dcjax.attitude import AttitudeCommand
from dcjax.controllers import Controller
from dcjax.vehicle import Vehicle


@dataclasses.dataclass(frozen=True)
class RateState:
    """∫ω̃ (rad), the previous ω̃ for the D term (rad/s)."""

    integral: jax.Array
    prev_err: jax.Array


jax.tree_util.register_dataclass(RateState, data_fields=["integral", "prev_err"], meta_fields=[])


def reference_rate(ctrl: Controller, cmd: AttitudeCommand, omega_b):
    """ω_r of (5.8) (flatness) or (5.19) (regulation), and ω̇_r of (5.12), body frame (lanes)."""
    s = ctrl.use_flatness
    omega_ff = lanes.scale(s, cmd.omega_ff)
    omega_r = lanes.sub(omega_ff, lanes.scale(ctrl.kq, cmd.err_qv))
    rel = lanes.sub(omega_b, omega_ff)
    qv_rate = lanes.scale(0.5, lanes.add(lanes.scale(cmd.err_q0, rel), lanes.cross(cmd.err_qv, rel)))
    omega_r_dot = lanes.sub(
        lanes.scale(s, lanes.sub(cmd.omega_dot_ff, lanes.cross(omega_b, cmd.omega_ff))),
        lanes.scale(s * ctrl.kq, qv_rate))
    return omega_r, omega_r_dot


def rate_control(vehicle: Vehicle, ctrl: Controller, cmd: AttitudeCommand, omega_b,
                 state: RateState, dt_rate):
    """Body torque, N m: τ = s(J ω̇_r - S(Jω) ω_r) - K_ω ω̃ - K_Dω dω̃/dt - K_Iω ∫ω̃ (lanes).

    s = 1 is (5.10); s = 0 with the PID gains is (5.19). dω̃/dt is a backward difference.
    """
    omega_r, omega_r_dot = reference_rate(ctrl, cmd, omega_b)
    err = lanes.sub(omega_b, omega_r)
    integral = lanes.add(state.integral, lanes.scale(dt_rate, err))
    d_err = lanes.scale(1.0 / dt_rate, lanes.sub(err, state.prev_err))
    j = lanes.split(vehicle.inertia)
    feedforward = lanes.sub(lanes.mul(j, omega_r_dot), lanes.cross(lanes.mul(j, omega_b), omega_r))
    k_p, k_d, k_i = (lanes.split(g) for g in (ctrl.k_omega, ctrl.kd_omega, ctrl.ki_omega))
    torque = tuple(ctrl.use_flatness * f - kp * e - kd * de - ki * i
                   for f, kp, e, kd, de, ki, i in zip(feedforward, k_p, err, k_d, d_err, k_i,
                                                      integral))
    return torque, RateState(integral=integral, prev_err=err)
