"""Each stage of the control hierarchy against an analytic case."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dcjax import circle, crazyflie, figure_eight, intel_aero, make_trajectory
from dcjax.model.delay import delay_line_prefill, delay_line_push, delay_line_read, split_delay
from dcjax.model.flatness import flat_outputs
from dcjax.model.motors import motor_response
from dcjax.model.rotation import attitude_error, hat, quat_to_rotation, rotation_to_quat, vee
from dcjax.model.trajectory import evaluate, position
from dcjax.model.vehicle import GRAVITY, allocation_inverse, allocation_matrix, wrench_from_thrusts
from dcjax.sim.closed_loop import reference_rotor_thrusts

F64 = jnp.float64
# Central differences with h = 1e-5 s on smooth signals: truncation ~h² ≈ 1e-10, round-off
# ~1e-16/h ≈ 1e-11 relative to values of order 1.
FD_TOL = 1e-7


def _run_delay_line(signal, delay, capacity=16):
    def body(buf, xs):
        i, x = xs
        buf = delay_line_push(buf, i, x)
        return buf, delay_line_read(buf, i, split_delay(delay))

    buf0 = jnp.zeros((capacity, signal.shape[1]), F64)
    n = signal.shape[0]
    return jax.lax.scan(body, buf0, (jnp.arange(n), signal))[1]


@pytest.mark.parametrize("d", [0, 1, 3, 7, 14])
def test_delay_line_delays_impulse_by_exactly_d_ticks(d):
    signal = jnp.zeros((40, 2), F64).at[5].set(jnp.array([1.0, -2.0]))
    out = np.asarray(_run_delay_line(signal, jnp.asarray(float(d), F64)))
    expected = np.zeros((40, 2))
    expected[5 + d] = [1.0, -2.0]
    np.testing.assert_array_equal(out, expected)


def test_fractional_delay_interpolates_neighbouring_taps():
    signal = jnp.zeros((30, 1), F64).at[4].set(1.0)
    out = np.asarray(_run_delay_line(signal, jnp.asarray(2.25, F64)))[:, 0]
    assert out[6] == pytest.approx(0.75) and out[7] == pytest.approx(0.25)
    assert np.sum(out) == pytest.approx(1.0)


@pytest.mark.parametrize("d", [0.0, 1.0, 2.5, 4.0, 6.75])
def test_slow_producer_fast_consumer_matches_per_tick_buffer(d):
    """A buffer at the producer's rate (3 consumer ticks per sample) reads exactly what a
    buffer written every consumer tick with the held value reads."""
    n, r = 60, 3
    samples = jnp.asarray(np.random.default_rng(0).normal(size=(n // r, 2)))
    held = jnp.repeat(samples, r, axis=0)
    per_tick = _run_delay_line(held, jnp.asarray(d, F64))

    def body(buf, k):
        buf = jax.lax.cond(k % r == 0, lambda b: delay_line_push(b, k // r, samples[k // r]),
                           lambda b: b, buf)
        return buf, delay_line_read(buf, k, split_delay(jnp.asarray(d, F64)), r)

    slow = jax.lax.scan(body, jnp.zeros((5, 2), F64), jnp.arange(n))[1]
    np.testing.assert_allclose(slow, per_tick, atol=1e-12)


def test_delay_line_prefill_returns_history():
    cap = 8
    history = jnp.arange(cap, dtype=F64)[:, None] * 10.0     # value 10·lag
    buf = delay_line_prefill(history, cap)
    buf = delay_line_push(buf, 0, jnp.array([-1.0], F64))
    for lag in range(1, cap):
        assert float(delay_line_read(buf, 0, split_delay(jnp.asarray(float(lag), F64)))[0]) == 10.0 * lag
    assert float(delay_line_read(buf, 0, split_delay(jnp.asarray(0.0, F64)))[0]) == -1.0


@pytest.mark.parametrize("make", [intel_aero, crazyflie])
def test_actuator_step_response_is_first_order_after_dead_time(make):
    """A command step through the Δ_η delay line and the motor lag (as in the physics step)."""
    veh = make(dtype=F64)
    dt, n = 1e-3, 200
    delay_steps = float(veh.mixer_delay) / dt
    decay = jnp.exp(-veh.motor_gain * dt)

    def body(carry, i):
        buf, eta = carry
        buf = delay_line_push(buf, i, jnp.ones(4, F64))     # step to 1 N at t = 0
        u = delay_line_read(buf, i, split_delay(jnp.asarray(delay_steps, F64)))
        eta = motor_response(eta, u, decay)
        return (buf, eta), eta

    _, eta = jax.lax.scan(body, (jnp.zeros((8, 4), F64), jnp.zeros(4, F64)), jnp.arange(n))
    t = (np.arange(n) + 1) * dt
    lam, dead = float(veh.motor_gain), float(veh.mixer_delay)
    expected = np.where(t > dead, 1.0 - np.exp(-lam * (t - dead)), 0.0)
    np.testing.assert_allclose(np.asarray(eta)[:, 0], expected, atol=1e-12)


@pytest.mark.parametrize("make", [intel_aero, crazyflie])
def test_mixer_inverts_allocation(make):
    veh = make(dtype=F64)
    b, b_inv = np.asarray(allocation_matrix(veh)), np.asarray(allocation_inverse(veh))
    np.testing.assert_allclose(b @ b_inv, np.eye(4), atol=1e-12)
    np.testing.assert_allclose(b_inv @ b, np.eye(4), atol=1e-12)
    eta = np.array([0.3, 0.1, 0.25, 0.2])
    np.testing.assert_allclose(wrench_from_thrusts(veh, jnp.asarray(eta)), b @ eta, rtol=1e-12)
    # X geometry: roll torque from the left/right pairs, yaw from spin directions.
    assert np.allclose(b[1], float(veh.arm) / np.sqrt(2) * np.array([1, 1, -1, -1]))
    assert np.allclose(b[3], float(veh.kappa) * np.array([1, -1, 1, -1]))


@pytest.mark.parametrize("make", [intel_aero, crazyflie])
def test_hover_needs_m_g(make):
    veh = make(dtype=F64)
    from dcjax import hover

    eta = np.asarray(reference_rotor_thrusts(veh, hover(dtype=F64), jnp.asarray(0.0, F64)))
    np.testing.assert_allclose(eta, float(veh.mass) * GRAVITY / 4, rtol=1e-12)


TRAJS = {
    "circle": lambda: circle(dtype=F64),
    "figure8": lambda: figure_eight(dtype=F64),
    "yawing": lambda: make_trajectory(center=(0, 0, 1), amplitude=(1, 0.5, 0.35),
                                      omega=(1.5, 1.1, 3.0), phase=(0, 0.3, 0.1),
                                      yaw=(0.2, 0.5, 0.9, 0.1), dtype=F64),
}


@pytest.mark.parametrize("name", sorted(TRAJS))
def test_trajectory_derivatives_against_finite_differences(name):
    traj, t, h = TRAJS[name](), 0.77, 1e-5
    ref = evaluate(traj, t)
    fd = lambda f: (np.asarray(f(t + h)) - np.asarray(f(t - h))) / (2 * h)  # noqa: E731
    np.testing.assert_allclose(fd(lambda s: evaluate(traj, s).pos), ref.vel, atol=FD_TOL)
    np.testing.assert_allclose(fd(lambda s: evaluate(traj, s).vel), ref.acc, atol=FD_TOL)
    np.testing.assert_allclose(fd(lambda s: evaluate(traj, s).acc), ref.jerk, atol=FD_TOL * 10)
    np.testing.assert_allclose(fd(lambda s: evaluate(traj, s).jerk), ref.snap, atol=FD_TOL * 100)
    np.testing.assert_allclose(fd(lambda s: evaluate(traj, s).yaw), ref.yaw_rate, atol=FD_TOL)
    np.testing.assert_allclose(position(traj, t), ref.pos, atol=1e-15)


@pytest.mark.parametrize("name", sorted(TRAJS))
@pytest.mark.parametrize("t", [0.0, 0.9, 2.3])
def test_flatness_against_finite_differences_of_desired_rotation(name, t):
    traj, h = TRAJS[name](), 1e-5
    flat = lambda s: flat_outputs(evaluate(traj, jnp.asarray(s, F64)))  # noqa: E731
    r, omega, omega_dot, thrust = flat(t)
    r_dot = (np.asarray(flat(t + h)[0]) - np.asarray(flat(t - h)[0])) / (2 * h)
    np.testing.assert_allclose(np.asarray(r).T @ r_dot, hat(omega), atol=FD_TOL)
    omega_fd = (np.asarray(flat(t + h)[1]) - np.asarray(flat(t - h)[1])) / (2 * h)
    np.testing.assert_allclose(omega_dot, omega_fd, atol=FD_TOL * 10)
    # R_d's z axis is the thrust direction, with magnitude |p̈_d - g|.
    acc = np.asarray(evaluate(traj, t).acc) + [0, 0, GRAVITY]
    np.testing.assert_allclose(np.asarray(r)[:, 2] * float(thrust), acc, atol=1e-12)
    np.testing.assert_allclose(np.asarray(r).T @ np.asarray(r), np.eye(3), atol=1e-12)


def test_attitude_error_of_known_rotation():
    axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    angle = 0.7
    q_err = np.concatenate([[np.cos(angle / 2)], np.sin(angle / 2) * axis])
    r_d = np.asarray(quat_to_rotation(jnp.asarray([0.9, 0.1, 0.3, -0.2]) / np.linalg.norm(
        [0.9, 0.1, 0.3, -0.2])))
    r = r_d @ np.asarray(quat_to_rotation(jnp.asarray(q_err)))
    _, q0, qv = attitude_error(jnp.asarray(r_d), jnp.asarray(r))
    np.testing.assert_allclose(q0, q_err[0], atol=1e-12)
    np.testing.assert_allclose(qv, q_err[1:], atol=1e-12)
    # And the quaternion round trip.
    q = rotation_to_quat(jnp.asarray(r))
    np.testing.assert_allclose(np.asarray(quat_to_rotation(q)), r, atol=1e-12)
    np.testing.assert_allclose(vee(np.array([[0, -3, 2], [3, 0, -1], [-2, 1, 0.0]])), [1, 2, 3])
