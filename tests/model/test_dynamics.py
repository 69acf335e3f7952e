"""Rigid-body physics and the integrators against analytic cases and scipy's solve_ivp."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from dcjax import crazyflie, intel_aero
from dcjax.model.dynamics import INTEGRATORS, RigidBodyState, rigid_body_deriv
from dcjax.model.motors import motor_response
from dcjax.model.rotation import quat_to_rotation
from dcjax.model.vehicle import GRAVITY, allocation_matrix

F64 = jnp.float64
# RK4 at 1 ms on a 1 s manoeuvre: measured ~1e-10 m; 1e-8 leaves room for summation order.
RK4_POS_TOL = 1e-8
# Semi-implicit Euler is first order: measured 5.7e-3 m over the same manoeuvre.
EULER_POS_TOL = 1e-2
# Semi-implicit Euler on a precessing body over 5 s: measured 0.7% momentum and 2.4% energy drift.
EULER_MOMENTUM_RTOL = 2e-2
EULER_ENERGY_RTOL = 5e-2
# Pure float64 round-off over 1000 steps.
ROUNDOFF = 1e-9


def _state(pos=(0, 0, 1.0), vel=(0, 0, 0), quat=(1.0, 0, 0, 0), omega=(0, 0, 0)):
    a = lambda x: jnp.asarray(x, F64)  # noqa: E731
    return RigidBodyState(pos=a(pos), vel=a(vel), quat=a(quat), omega_b=a(omega))


def _constant_wrench(thrust, torque):
    w = (jnp.asarray(thrust, F64), jnp.asarray(torque, F64))
    return lambda stage: w


def _integrate(vehicle, state, wrench_at, n, dt, integrator="rk4"):
    step = INTEGRATORS[integrator]

    def body(s, _):
        return step(vehicle, s, wrench_at, dt), None

    return jax.lax.scan(body, state, length=n)[0]


@pytest.mark.parametrize("make", [intel_aero, crazyflie])
@pytest.mark.parametrize("integrator", sorted(INTEGRATORS))
def test_hover_equilibrium(make, integrator):
    veh = make(dtype=F64)
    s = _integrate(veh, _state(), _constant_wrench(veh.mass * GRAVITY, [0, 0, 0]), 2000, 1e-3,
                   integrator)
    np.testing.assert_allclose(s.pos, [0, 0, 1.0], atol=ROUNDOFF)
    np.testing.assert_allclose(s.vel, 0.0, atol=ROUNDOFF)


@pytest.mark.parametrize("integrator", sorted(INTEGRATORS))
def test_free_fall(integrator):
    veh = crazyflie(dtype=F64)
    v0 = np.array([1.0, -0.5, 2.0])
    t = 1.0
    s = _integrate(veh, _state(vel=v0), _constant_wrench(0.0, [0, 0, 0]), 1000, 1e-3, integrator)
    expected = np.array([0, 0, 1.0]) + v0 * t + 0.5 * np.array([0, 0, -GRAVITY]) * t**2
    # Semi-implicit Euler's position lags the exact parabola by g·dt·t/2 = 4.9 mm after 1 s.
    tol = 1e-9 if integrator == "rk4" else 0.5 * GRAVITY * 1e-3 * t * 1.01
    np.testing.assert_allclose(s.pos, expected, atol=tol)


@pytest.mark.parametrize("integrator", sorted(INTEGRATORS))
def test_torque_free_rotation_conserves_momentum_and_stays_orthonormal(integrator):
    veh = intel_aero(dtype=F64)   # Jx = Jy != Jz: a precessing body
    s0 = _state(omega=(3.0, -1.0, 6.0))
    j = np.asarray(veh.inertia)

    def momentum_world(s):
        return np.asarray(quat_to_rotation(s.quat)) @ (j * np.asarray(s.omega_b))

    s = _integrate(veh, s0, _constant_wrench(0.0, [0, 0, 0]), 5000, 1e-3, integrator)
    rk4 = integrator == "rk4"
    tol_l, tol_e = (1e-9, 1e-9) if rk4 else (EULER_MOMENTUM_RTOL, EULER_ENERGY_RTOL)
    l0 = momentum_world(s0)
    np.testing.assert_allclose(momentum_world(s), l0, atol=tol_l * np.max(np.abs(l0)))
    energy = lambda s: 0.5 * np.sum(j * np.asarray(s.omega_b) ** 2)  # noqa: E731
    np.testing.assert_allclose(energy(s), energy(s0), rtol=tol_e)
    r = np.asarray(quat_to_rotation(s.quat))
    np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=1e-12)


def _manoeuvre_commands(veh, n, dt):
    """Per-rotor commands (n, 4): hover plus sinusoidal differential thrust (rolls, pitches, yaws)."""
    t = np.arange(n) * dt
    hover = float(veh.mass) * GRAVITY / 4
    phases = np.array([0.0, 1.3, 2.1, 4.0])
    return hover * (1.0 + 0.08 * np.sin(2 * np.pi * 1.5 * t[:, None] + phases))


def _reference_solution(veh, u, dt):
    """Plant (rigid body + motor lag) with solve_ivp (DOP853, rtol 1e-12) interval by interval."""
    m, j, lam = float(veh.mass), np.asarray(veh.inertia), float(veh.motor_gain)
    b = np.asarray(allocation_matrix(veh))

    def f(_, y, cmd):
        v, q, w, eta = y[3:6], y[6:10], y[10:13], y[13:17]
        qw, qx, qy, qz = q
        z = np.array([2 * (qx * qz + qw * qy), 2 * (qy * qz - qw * qx), 1 - 2 * (qx * qx + qy * qy)])
        wrench = b @ eta
        acc = np.array([0, 0, -GRAVITY]) + wrench[0] * z / m
        qdot = 0.5 * np.array([-qx * w[0] - qy * w[1] - qz * w[2],
                               qw * w[0] + qy * w[2] - qz * w[1],
                               qw * w[1] + qz * w[0] - qx * w[2],
                               qw * w[2] + qx * w[1] - qy * w[0]])
        wdot = (wrench[1:] - np.cross(w, j * w)) / j
        return np.concatenate([v, acc, qdot, wdot, -lam * (eta - cmd)])

    y = np.concatenate([[0, 0, 1.0], [0.2, 0, 0], [1, 0, 0, 0], [0, 0, 0], u[0]])
    for cmd in u:
        y = solve_ivp(f, (0, dt), y, args=(cmd,), method="DOP853", rtol=1e-12, atol=1e-14).y[:, -1]
    return y


def _dcjax_solution(veh, u, dt, integrator):
    alloc = allocation_matrix(veh)
    decay_half = jnp.exp(-veh.motor_gain * dt / 2)
    decays = (1.0, decay_half, decay_half**2)
    step = INTEGRATORS[integrator]

    def body(carry, cmd):
        s, eta = carry

        def wrench_at(stage):
            w = alloc @ motor_response(eta, cmd, decays[stage])
            return w[0], w[1:]

        return (step(veh, s, wrench_at, dt), motor_response(eta, cmd, decays[2])), None

    (s, _), _ = jax.lax.scan(body, (_state(vel=(0.2, 0, 0)), jnp.asarray(u[0])), jnp.asarray(u))
    return s


@pytest.mark.parametrize("integrator,tol", [("rk4", RK4_POS_TOL),
                                            ("semi_implicit_euler", EULER_POS_TOL)])
def test_integrator_against_solve_ivp(integrator, tol):
    veh = crazyflie(dtype=F64)
    dt, n = 1e-3, 1000
    u = _manoeuvre_commands(veh, n, dt)
    ref = _reference_solution(veh, u, dt)
    s = _dcjax_solution(veh, u, dt, integrator)
    pos_err = np.max(np.abs(np.asarray(s.pos) - ref[0:3]))
    quat_err = np.max(np.abs(np.asarray(s.quat) - ref[6:10]))
    print(f"{integrator}: max |Δp| = {pos_err:.3e} m, max |Δq| = {quat_err:.3e} after 1 s")
    assert np.max(np.abs(ref[0:3] - [0.2, 0, 1.0])) > 0.05, "the manoeuvre must actually move"
    assert pos_err < tol
    assert quat_err < tol * 10


def test_rk4_converges_at_fourth_order():
    veh = crazyflie(dtype=F64)
    errs = []
    ref_u = _manoeuvre_commands(veh, 500, 2e-3)
    ref = _reference_solution(veh, ref_u, 2e-3)
    for dt, n, rep in ((2e-3, 500, 1), (1e-3, 1000, 2)):
        u = np.repeat(ref_u, rep, axis=0)   # the same piecewise-constant input at both steps
        s = _dcjax_solution(veh, u, dt, "rk4")
        errs.append(np.max(np.abs(np.asarray(s.pos) - ref[0:3])))
    order = np.log2(errs[0] / errs[1])
    assert order > 3.5, f"observed order {order:.2f} (errors {errs})"


def test_deriv_translational_matches_newton():
    veh = intel_aero(dtype=F64)
    angle = 0.3
    q = (np.cos(angle / 2), np.sin(angle / 2), 0.0, 0.0)   # roll by 0.3 rad
    d = rigid_body_deriv(veh, _state(quat=q), jnp.asarray(30.0, F64), jnp.zeros(3, F64))
    expected = np.array([0, -np.sin(angle), np.cos(angle)]) * 30.0 / 2.40 + [0, 0, -GRAVITY]
    np.testing.assert_allclose(d.vel, expected, rtol=1e-12)


def test_flapping_moment_tilts_the_vehicle_away_from_its_body_velocity():
    """τ_A = c·(v_b × e_z) with v_b = Rᵀv: yawed by 90°, a world velocity along +x is the
    body's −y, so the moment rolls the vehicle (−c/J_x); off (the chapter's plant) it is 0."""
    veh = dataclasses.replace(crazyflie(dtype=F64), flapping_moment=jnp.asarray(3.8e-4, F64))
    yaw = np.pi / 2
    state = _state(vel=(1.0, 0.0, 0.0), quat=(np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)))
    on = rigid_body_deriv(veh, state, jnp.asarray(0.3, F64), jnp.zeros(3, F64), True)
    np.testing.assert_allclose(np.asarray(on.omega_b), [-3.8e-4 / 1.57e-5, 0.0, 0.0],
                               rtol=1e-12, atol=1e-9)
    off = rigid_body_deriv(veh, state, jnp.asarray(0.3, F64), jnp.zeros(3, F64))
    assert np.all(np.asarray(off.omega_b) == 0.0)
    np.testing.assert_array_equal(np.asarray(on.vel), np.asarray(off.vel))   # no force


def test_a_plant_with_a_flapping_moment_flies_it_only_with_the_switch_on():
    """check_delays refuses to fly a flapping plant without SimConfig.flapping (it would be
    silently dropped); capacities_for_all turns it on; the closed loop then flies it (a circle
    off by cm instead of mm under the chapter's Comb. DC gains), and c = 0 in the same program
    flies the chapter's plant."""
    import dcjax
    from dcjax.errors import DcjaxError
    from dcjax.sim.clock import SimConfig, capacities_for_all, check_delays

    base = crazyflie(dtype=F64)
    flapping = dataclasses.replace(base, flapping_moment=jnp.asarray(3.8e-4, F64))
    plants = dcjax.stack([base, flapping])
    cfg = SimConfig(duration=2.0, dtype="float64")
    with pytest.raises(DcjaxError, match="SimConfig.flapping"):
        check_delays(plants, cfg)
    flying = capacities_for_all(plants, cfg)
    assert flying.flapping and not capacities_for_all(base, cfg).flapping
    ctrl = dcjax.controller("comb_dc", base, dtype=F64)
    m = dcjax.rollout_batch(plants, dcjax.stack([ctrl] * 2),
                            dcjax.stack([dcjax.circle(dtype=F64)] * 2), config=flying)
    reference = dcjax.rollout_batch(dcjax.stack([base]), dcjax.stack([ctrl]),
                                    dcjax.stack([dcjax.circle(dtype=F64)]), config=cfg)
    np.testing.assert_allclose(np.asarray(m.rmse)[0], np.asarray(reference.rmse)[0], rtol=1e-12)
    assert np.asarray(m.rmse)[1] > 3.0 * np.asarray(m.rmse)[0]
