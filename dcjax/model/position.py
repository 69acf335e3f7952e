"""The position loop: desired force (5.9)/(5.18) and its delay compensation (5.14).

Runs at the position rate. Its output is one packet for the attitude loop: the desired force
f_d, the force rate ḟ̄ (for the mixer's Ṫ_d), and the reference yaw, ω_d and ω̇_d of the tick
that produced it (from differential flatness), as from a separate position computer.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from dcjax.model.controllers import Controller, lead_times, lowpass_gain
from dcjax.model.dynamics import RigidBodyState
from dcjax.model.flatness import flat_outputs
from dcjax.model.rotation import matvec, matvec_t, quat_to_rotation
from dcjax.model.trajectory import Reference
from dcjax.model.vehicle import GRAVITY, Vehicle

PACKET_WIDTH = 13  # f_d (3), ḟ̄ (3), ψ_d (1), ω_d (3), ω̇_d (3)


@dataclasses.dataclass(frozen=True)
class PositionState:
    """Memory of the position loop: ∫p̃ (m s), the previous f̄ (N), the filtered ḟ̄ (N/s)."""

    integral: jax.Array
    prev_force: jax.Array
    force_rate: jax.Array


jax.tree_util.register_dataclass(
    PositionState, data_fields=["integral", "prev_force", "force_rate"], meta_fields=[]
)


def desired_force(vehicle: Vehicle, ctrl: Controller, ref: Reference, body: RigidBodyState,
                  integral):
    """f̄ = m(-g + p̈_d - K_P p̃ - K_D (v - ṗ_d) - K_I ∫p̃), N, world frame.

    With K_P = K_v K_p and K_D = K_p + K_v this is exactly (5.9) with (5.7) and (5.11) inserted,
    and with K_I > 0 it is the cascaded PID (5.18).
    """
    p_err = body.pos - ref.pos
    v_err = body.vel - ref.vel
    k_p = ctrl.kv * ctrl.kp
    k_d = ctrl.kp + ctrl.kv
    gravity_up = jnp.zeros_like(ref.acc).at[2].set(GRAVITY)
    return vehicle.mass * (gravity_up + ref.acc - k_p * p_err - k_d * v_err - ctrl.ki * integral)


def compensated_force(ctrl: Controller, force, force_rate, rot):
    """(5.14): f_d = f̄ + R (Λ_f⁻¹ + Δ_f) Rᵀ ḟ̄, the lead applied in the body frame (R current)."""
    tau_f, _ = lead_times(ctrl)
    lead_b = jnp.stack([tau_f[0], tau_f[0], tau_f[1]])
    return force + matvec(rot, lead_b * matvec_t(rot, force_rate))


def position_control(vehicle: Vehicle, ctrl: Controller, ref: Reference, body: RigidBodyState,
                     state: PositionState, dt_pos):
    """One position-loop tick. Returns (packet (PACKET_WIDTH,), new state).

    ḟ̄ is the one-step forward prediction of the chapter: the backward difference of f̄ at the
    loop's own rate, optionally low-passed (ctrl.force_rate_tau).
    """
    integral = state.integral + (body.pos - ref.pos) * dt_pos
    force = desired_force(vehicle, ctrl, ref, body, integral)
    raw_rate = (force - state.prev_force) / dt_pos
    force_rate = state.force_rate + lowpass_gain(ctrl.force_rate_tau, dt_pos) * (
        raw_rate - state.force_rate)
    f_d = compensated_force(ctrl, force, force_rate, quat_to_rotation(body.quat))
    _, omega_d, omega_dot_d, _ = flat_outputs(ref)
    packet = jnp.concatenate([f_d, force_rate, ref.yaw[None], omega_d, omega_dot_d])
    return packet, PositionState(integral=integral, prev_force=force, force_rate=force_rate)


def unpack(packet):
    """Split a packet into (f_d, ḟ̄, ψ_d, ω_d, ω̇_d)."""
    return packet[0:3], packet[3:6], packet[6], packet[7:10], packet[10:13]
