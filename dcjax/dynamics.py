"""Rigid-body dynamics (5.1)-(5.2) and the integrators that advance them one physics step.

State: p (world, m), v (world, m/s), q (unit quaternion body -> world, scalar-first), ω (body,
rad/s). Input: collective thrust T (N, along body z) and body torque τ (N m).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from dcjax import lanes
from dcjax.vehicle import GRAVITY, Vehicle


@dataclasses.dataclass(frozen=True)
class RigidBodyState:
    pos: jax.Array
    vel: jax.Array
    quat: jax.Array
    omega_b: jax.Array


jax.tree_util.register_dataclass(
    RigidBodyState, data_fields=["pos", "vel", "quat", "omega_b"], meta_fields=[]
)


def split_state(state: RigidBodyState) -> RigidBodyState:
    """The state with every vector as lanes (`dcjax.lanes`), the hot loop's form."""
    return RigidBodyState(*(lanes.split(x) for x in (state.pos, state.vel, state.quat,
                                                     state.omega_b)))


def join_state(state: RigidBodyState) -> RigidBodyState:
    return RigidBodyState(*(lanes.join(x) for x in (state.pos, state.vel, state.quat,
                                                    state.omega_b)))


def aerodynamic_force(vehicle: Vehicle, vel):
    """f_A (world, N) of (5.3): linear drag, zero by default (the chapter); τ_A = 0."""
    return lanes.scale(-vehicle.drag_coeff, vel)


def rigid_body_deriv_lanes(vehicle: Vehicle, state: RigidBodyState, thrust,
                           torque_b) -> RigidBodyState:
    """Time derivative of the state, in lanes: ṗ = v, v̇ = g + (T R e3 + f_A)/m,
    q̇ = ½ q ⊗ (0, ω), J ω̇ = -ω × (J ω) + τ (J diagonal)."""
    j = lanes.split(vehicle.inertia)
    body_z = lanes.body_z_axis(state.quat)
    force = lanes.add(lanes.scale(thrust, body_z), aerodynamic_force(vehicle, state.vel))
    ax, ay, az = lanes.scale(1.0 / vehicle.mass, force)
    omega = state.omega_b
    quat_dot = lanes.scale(0.5, lanes.quat_times_vector(state.quat, omega))
    gyro = lanes.cross(omega, lanes.mul(j, omega))
    omega_dot = tuple((t - g) / ji for t, g, ji in zip(torque_b, gyro, j))
    return RigidBodyState(pos=state.vel, vel=(ax, ay, az - GRAVITY), quat=quat_dot,
                          omega_b=omega_dot)


def _axpy(a, x: RigidBodyState, y: RigidBodyState) -> RigidBodyState:
    return jax.tree.map(lambda xi, yi: yi + a * xi, x, y)


def rk4_step_lanes(vehicle, state, wrench_at, dt) -> RigidBodyState:
    """Classic RK4 over one step on a state in lanes; `wrench_at(c)` gives (T, τ lanes) at
    t0 + c·dt for c in {0, ½, 1}.

    The rotors' thrust varies inside the step (the motor lag is solved exactly there), so the
    stages see the true wrench at their own times and the scheme keeps fourth order.
    """
    w0, wm, w1 = wrench_at(0), wrench_at(1), wrench_at(2)
    k1 = rigid_body_deriv_lanes(vehicle, state, *w0)
    k2 = rigid_body_deriv_lanes(vehicle, _axpy(0.5 * dt, k1, state), *wm)
    k3 = rigid_body_deriv_lanes(vehicle, _axpy(0.5 * dt, k2, state), *wm)
    k4 = rigid_body_deriv_lanes(vehicle, _axpy(dt, k3, state), *w1)
    incr = jax.tree.map(lambda a, b, c, d: (a + 2.0 * b + 2.0 * c + d) * (dt / 6.0), k1, k2, k3, k4)
    new = jax.tree.map(jnp.add, state, incr)
    return dataclasses.replace(new, quat=lanes.normalize(new.quat))


def semi_implicit_euler_step_lanes(vehicle, state, wrench_at, dt) -> RigidBodyState:
    """First-order symplectic Euler: ω and v first (with the mid-step wrench), then q by the
    exact exponential map of the new ω, then p with the new v. Cheaper than RK4 by ~4x."""
    thrust, torque_b = wrench_at(1)
    deriv = rigid_body_deriv_lanes(vehicle, state, thrust, torque_b)
    omega = lanes.add(state.omega_b, lanes.scale(dt, deriv.omega_b))
    vel = lanes.add(state.vel, lanes.scale(dt, deriv.vel))
    half = lanes.scale(0.5 * dt, omega)
    angle = jnp.sqrt(lanes.dot(half, half) + 1e-30)
    dq = (jnp.cos(angle), *lanes.scale(jnp.sin(angle) / angle, half))
    quat = lanes.normalize(lanes.quat_multiply(state.quat, dq))
    return RigidBodyState(pos=lanes.add(state.pos, lanes.scale(dt, vel)), vel=vel, quat=quat,
                          omega_b=omega)


def _on_arrays(step_lanes):
    """The integrator on a state of arrays, with `wrench_at` giving (T, τ (3,))."""
    def step(vehicle, state, wrench_at, dt) -> RigidBodyState:
        def wrench_lanes(stage):
            thrust, torque = wrench_at(stage)
            return thrust, lanes.split(torque)

        return join_state(step_lanes(vehicle, split_state(state), wrench_lanes, dt))

    step.__doc__ = step_lanes.__doc__
    step.__name__ = step_lanes.__name__.removesuffix("_lanes")
    return step


def rigid_body_deriv(vehicle: Vehicle, state: RigidBodyState, thrust, torque_b) -> RigidBodyState:
    """`rigid_body_deriv_lanes` on a state of arrays."""
    return join_state(rigid_body_deriv_lanes(vehicle, split_state(state), thrust,
                                             lanes.split(torque_b)))


rk4_step = _on_arrays(rk4_step_lanes)
semi_implicit_euler_step = _on_arrays(semi_implicit_euler_step_lanes)

# the closed loop integrates in lanes; the array forms serve tests and system identification
INTEGRATORS = {"rk4": rk4_step, "semi_implicit_euler": semi_implicit_euler_step}
LANE_INTEGRATORS = {"rk4": rk4_step_lanes, "semi_implicit_euler": semi_implicit_euler_step_lanes}
