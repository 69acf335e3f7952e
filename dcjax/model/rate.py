"""The rate (angular-velocity) loop: body torque from (5.8)+(5.10) with (5.12), or (5.19).

Runs at the mixer rate. One law covers both: the flatness terms are scaled by
ctrl.use_flatness, and the I and D gains of (5.19) are zero for the flatness controllers.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from dcjax.model.attitude import AttitudeCommand
from dcjax.model.controllers import Controller
from dcjax.model.vehicle import Vehicle


@dataclasses.dataclass(frozen=True)
class RateState:
    """∫ω̃ (rad), the previous ω̃ for the D term (rad/s)."""

    integral: jax.Array
    prev_err: jax.Array


jax.tree_util.register_dataclass(RateState, data_fields=["integral", "prev_err"], meta_fields=[])


def reference_rate(ctrl: Controller, cmd: AttitudeCommand, omega_b):
    """ω_r of (5.8) (flatness) or (5.19) (regulation), and ω̇_r of (5.12), body frame."""
    s = ctrl.use_flatness
    omega_ff = s * cmd.omega_ff
    omega_r = omega_ff - ctrl.kq * cmd.err_qv
    rel = omega_b - omega_ff
    qv_rate = 0.5 * (cmd.err_q0 * rel + jnp.cross(cmd.err_qv, rel))
    omega_r_dot = s * (cmd.omega_dot_ff - jnp.cross(omega_b, cmd.omega_ff)) - s * ctrl.kq * qv_rate
    return omega_r, omega_r_dot


def rate_control(vehicle: Vehicle, ctrl: Controller, cmd: AttitudeCommand, omega_b,
                 state: RateState, dt_rate):
    """Body torque, N m: τ = s(J ω̇_r - S(Jω) ω_r) - K_ω ω̃ - K_Dω dω̃/dt - K_Iω ∫ω̃.

    s = 1 is (5.10); s = 0 with the PID gains is (5.19). dω̃/dt is a backward difference.
    """
    omega_r, omega_r_dot = reference_rate(ctrl, cmd, omega_b)
    err = omega_b - omega_r
    integral = state.integral + err * dt_rate
    d_err = (err - state.prev_err) / dt_rate
    j = vehicle.inertia
    feedforward = j * omega_r_dot - jnp.cross(j * omega_b, omega_r)
    torque = (ctrl.use_flatness * feedforward - ctrl.k_omega * err - ctrl.kd_omega * d_err
              - ctrl.ki_omega * integral)
    return torque, RateState(integral=integral, prev_err=err)
