"""The attitude loop: desired attitude from the force (5.15) and the attitude error (5.8)/(5.19).

Runs at the attitude rate on the (delayed) position packet. It hands the rate loop what (5.8),
(5.10), (5.12) and (5.19) need: the error quaternion and the feed-forward rates R̃ᵀω_d, R̃ᵀω̇_d.
"""

from __future__ import annotations

import dataclasses

import jax

from dcjax.model.dynamics import RigidBodyState
from dcjax.model.flatness import desired_rotation
from dcjax.model.position import unpack
from dcjax.model.rotation import attitude_error, matvec_t, normalize, quat_to_rotation


@dataclasses.dataclass(frozen=True)
class AttitudeCommand:
    """What the attitude loop holds for the rate loop and mixer until its next tick.

    force_d: f_d, N (world); force_rate: ḟ̄, N/s (world); err_q0, err_qv: q̃ of R̃ = R_dᵀR;
    omega_ff, omega_dot_ff: R̃ᵀω_d (rad/s) and R̃ᵀω̇_d (rad/s²) in the body frame.
    """

    force_d: jax.Array
    force_rate: jax.Array
    err_q0: jax.Array
    err_qv: jax.Array
    omega_ff: jax.Array
    omega_dot_ff: jax.Array


jax.tree_util.register_dataclass(
    AttitudeCommand,
    data_fields=["force_d", "force_rate", "err_q0", "err_qv", "omega_ff", "omega_dot_ff"],
    meta_fields=[],
)


def attitude_control(packet, body: RigidBodyState) -> AttitudeCommand:
    """One attitude tick: ẑ_d = f_d/|f_d| and ψ_d give R_d (5.15); q̃ from R̃ = R_dᵀR."""
    f_d, force_rate, yaw_d, omega_d, omega_dot_d = unpack(packet)
    r_d = desired_rotation(normalize(f_d), yaw_d)
    r_err, q0, qv = attitude_error(r_d, quat_to_rotation(body.quat))
    return AttitudeCommand(force_d=f_d, force_rate=force_rate, err_q0=q0, err_qv=qv,
                           omega_ff=matvec_t(r_err, omega_d),
                           omega_dot_ff=matvec_t(r_err, omega_dot_d))
