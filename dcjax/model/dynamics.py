"""Rigid-body dynamics (5.1)-(5.2) and the integrators that advance them one physics step.

State: p (world, m), v (world, m/s), q (unit quaternion body -> world, scalar-first), ω (body,
rad/s). Input: collective thrust T (N, along body z) and body torque τ (N m).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from dcjax.model.rotation import body_z_axis, matvec_t, normalize, quat_multiply, quat_to_rotation
from dcjax.model.vehicle import GRAVITY, Vehicle


@dataclasses.dataclass(frozen=True)
class RigidBodyState:
    pos: jax.Array
    vel: jax.Array
    quat: jax.Array
    omega_b: jax.Array


jax.tree_util.register_dataclass(
    RigidBodyState, data_fields=["pos", "vel", "quat", "omega_b"], meta_fields=[]
)


def flapping_torque(flapping_moment, vel_b):
    """τ_A = c·(v_b × e_z) (body, N m) at body velocities vel_b (..., 3): the moment that tilts
    the vehicle away from its horizontal velocity (roll +c·v_b,y, pitch −c·v_b,x, no yaw;
    docs/model.md §1). The simulator's step and the identification model both use it."""
    return flapping_moment * jnp.stack([vel_b[..., 1], -vel_b[..., 0],
                                        jnp.zeros_like(vel_b[..., 2])], axis=-1)


def aerodynamic_wrench(vehicle: Vehicle, state: RigidBodyState, flapping: bool = False):
    """f_A (world, N) and τ_A (body, N m) of (5.3): linear drag, and the flapping moment when
    `flapping` (static: off, the chapter's model, it costs nothing; on, 13–18 % of the forward
    rate, so only plants that have one turn it on, through SimConfig.flapping)."""
    if flapping:       # v_b = Rᵀ v
        tau = flapping_torque(vehicle.flapping_moment,
                              matvec_t(quat_to_rotation(state.quat), state.vel))
    else:
        tau = jnp.zeros_like(state.omega_b)
    return -vehicle.drag_coeff * state.vel, tau


def rigid_body_deriv(vehicle: Vehicle, state: RigidBodyState, thrust, torque_b,
                     flapping: bool = False) -> RigidBodyState:
    """Time derivative of the state: ṗ = v, v̇ = g + (T R e3 + f_A)/m, q̇ = ½ q ⊗ (0, ω),
    J ω̇ = -ω × (J ω) + τ + τ_A (J diagonal)."""
    f_aero, tau_aero = aerodynamic_wrench(vehicle, state, flapping)
    gravity = jnp.zeros_like(state.vel).at[2].set(-GRAVITY)
    acc = gravity + (thrust * body_z_axis(state.quat) + f_aero) / vehicle.mass
    omega = state.omega_b
    quat_dot = 0.5 * quat_multiply(state.quat, jnp.concatenate([jnp.zeros_like(omega[:1]), omega]))
    j = vehicle.inertia
    omega_dot = (torque_b + tau_aero - jnp.cross(omega, j * omega)) / j
    return RigidBodyState(pos=state.vel, vel=acc, quat=quat_dot, omega_b=omega_dot)


def _axpy(a, x: RigidBodyState, y: RigidBodyState) -> RigidBodyState:
    return jax.tree.map(lambda xi, yi: yi + a * xi, x, y)


def rk4_step(vehicle, state, wrench_at, dt, flapping: bool = False) -> RigidBodyState:
    """Classic RK4 over one step; `wrench_at(c)` gives (T, τ) at t0 + c·dt for c in {0, ½, 1}.

    The rotors' thrust varies inside the step (the motor lag is solved exactly there), so the
    stages see the true wrench at their own times and the scheme keeps fourth order.
    """
    w0, wm, w1 = wrench_at(0), wrench_at(1), wrench_at(2)
    k1 = rigid_body_deriv(vehicle, state, *w0, flapping)
    k2 = rigid_body_deriv(vehicle, _axpy(0.5 * dt, k1, state), *wm, flapping)
    k3 = rigid_body_deriv(vehicle, _axpy(0.5 * dt, k2, state), *wm, flapping)
    k4 = rigid_body_deriv(vehicle, _axpy(dt, k3, state), *w1, flapping)
    incr = jax.tree.map(lambda a, b, c, d: (a + 2.0 * b + 2.0 * c + d) * (dt / 6.0), k1, k2, k3, k4)
    new = jax.tree.map(jnp.add, state, incr)
    return dataclasses.replace(new, quat=normalize(new.quat))


def semi_implicit_euler_step(vehicle, state, wrench_at, dt,
                             flapping: bool = False) -> RigidBodyState:
    """First-order symplectic Euler: ω and v first (with the mid-step wrench), then q by the
    exact exponential map of the new ω, then p with the new v. Cheaper than RK4 by ~4x."""
    thrust, torque_b = wrench_at(1)
    deriv = rigid_body_deriv(vehicle, state, thrust, torque_b, flapping)
    omega = state.omega_b + dt * deriv.omega_b
    vel = state.vel + dt * deriv.vel
    half = 0.5 * dt * omega
    angle = jnp.sqrt(jnp.sum(half * half) + 1e-30)
    dq = jnp.concatenate([jnp.cos(angle)[None], jnp.sin(angle) / angle * half])
    quat = normalize(quat_multiply(state.quat, dq))
    return RigidBodyState(pos=state.pos + dt * vel, vel=vel, quat=quat, omega_b=omega)


INTEGRATORS = {"rk4": rk4_step, "semi_implicit_euler": semi_implicit_euler_step}
