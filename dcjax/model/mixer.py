"""The mixer: rotor commands from the desired wrench, (5.20), with the compensation of (5.17).

Runs at the mixer rate. T_d = f_d·ẑ uses the current body z axis (5.15).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from dcjax.model.attitude import AttitudeCommand
from dcjax.model.controllers import Controller, lead_times, lowpass_gain
from dcjax.model.rotation import body_z_axis, dot, matvec


@dataclasses.dataclass(frozen=True)
class MixerState:
    """The previous torque (N m) and the filtered torque rate (N m/s) for ẇ_d."""

    prev_torque: jax.Array
    torque_rate: jax.Array


jax.tree_util.register_dataclass(MixerState, data_fields=["prev_torque", "torque_rate"],
                                 meta_fields=[])


def wrench_rate(ctrl: Controller, cmd: AttitudeCommand, body_z, torque, state: MixerState,
                dt_mix):
    """ẇ_d built from each part at the rate it really changes (docs/model.md §4).

    Ṫ_d = ḟ̄·ẑ from the position loop's ḟ̄; τ̇ is the backward difference at the mixer rate,
    low-passed with ctrl.torque_rate_tau (default T_pos/2), because τ_d carries feed-forward
    held at the position rate and its raw difference is a pulse train that saturates the rotors.
    """
    raw = (torque - state.prev_torque) / dt_mix
    torque_rate = state.torque_rate + lowpass_gain(ctrl.torque_rate_tau, dt_mix) * (
        raw - state.torque_rate)
    thrust_rate = dot(cmd.force_rate, body_z)
    rate = jnp.concatenate([thrust_rate[None], torque_rate])
    return rate, MixerState(prev_torque=torque, torque_rate=torque_rate)


def mix(ctrl: Controller, cmd: AttitudeCommand, quat, torque, alloc_inv, eta_max,
        state: MixerState, dt_mix):
    """u = B⁻¹w_d + (Λ_η⁻¹ + Δ_η) B⁻¹ẇ_d, clipped to [0, η_max] per rotor (5.17); the lead is
    switched off by ctrl.mixer_dc, leaving (5.20). Returns (u (4,), N; new state)."""
    body_z = body_z_axis(quat)
    thrust = dot(cmd.force_d, body_z)
    wrench = jnp.concatenate([thrust[None], torque])
    rate, state = wrench_rate(ctrl, cmd, body_z, torque, state, dt_mix)
    _, tau_eta = lead_times(ctrl)
    u = matvec(alloc_inv, wrench + tau_eta * rate)
    return jnp.clip(u, 0.0, eta_max), state
