"""The Crazyflie firmware's Mellinger controller: each stage against hand-computed values (force,
thrust projection, eR with no ½ and the pitch sign, the clamps, the reset at thrust <= 0, the yaw
negation), the sign chain from a body rate to the body torque, its parameters by firmware names,
and a hover whose z integral saturates, whose sag equals the closed form."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dcjax.errors import DcjaxError
from dcjax.model import crazyflie_mellinger as mel
from dcjax.model import crazyflie_pid as fw
from dcjax.model.trajectory import hover
from dcjax.model.vehicle import GRAVITY, crazyflie, wrench_from_thrusts
from dcjax.sim.api import simulate_trace
from dcjax.sim.clock import SimConfig

F64 = jnp.float64
DT = 1.0 / 500.0
SAG_TOL_M = 1e-4     # the hover's height error against the closed form after 6 s (settled)


@pytest.fixture(autouse=True)
def _x64():
    with jax.enable_x64(True):
        yield


def ctrl(**kw):
    return mel.crazyflie_mellinger(F64, **kw)


def quat_about(axis, angle):
    q = np.zeros(4)
    q[0], q[1 + axis] = np.cos(angle / 2), np.sin(angle / 2)
    return jnp.asarray(q, F64)


def zero_state():
    return mel.MellingerState(i_error=jnp.zeros(3, F64), i_error_m=jnp.zeros(3, F64),
                              prev_ew=jnp.zeros(2, F64))


def test_the_force_is_feedforward_pid_plus_weight_with_the_integral_updated_first():
    """e = (0.5, 0.5, 0.5), ∫e = 0.001 after one 2 ms tick: F.x = 0.4·0.5 + 0.2·(0 − 0.1) +
    0.05·0.001, F.y = 0.2 + 0.04 + 0.00005, F.z = 0.029·9.81 + 1.25·0.5 + 0.4·(−0.3) + 0.00005."""
    force, i_error = mel.mellinger_force(ctrl(), jnp.array([1.0, 2.0, 1.5]),
                                         jnp.array([0.5, 1.5, 1.0]), jnp.array([0.1, -0.2, 0.3]),
                                         jnp.zeros(3, F64), DT)
    np.testing.assert_allclose(np.asarray(i_error), [0.001] * 3, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(force), [0.18005, 0.24005,
                                                   0.029 * GRAVITY + 0.625 - 0.12 + 0.00005],
                               rtol=1e-12)
    # a full-state setpoint's velocity and acceleration enter as kd·v_sp and m·a_sp
    with_ff, _ = mel.mellinger_force(ctrl(), jnp.array([1.0, 2.0, 1.5]),
                                     jnp.array([0.5, 1.5, 1.0]), jnp.array([0.1, -0.2, 0.3]),
                                     jnp.zeros(3, F64), DT, setpoint_vel=jnp.array([1.0, 0, 0]),
                                     setpoint_acc=jnp.array([0, 0, 2.0]))
    np.testing.assert_allclose(np.asarray(with_ff - force), [0.2, 0.0, 0.029 * 2.0], atol=1e-12)


def test_position_integrals_are_clamped_to_their_ranges():
    _, i_error = mel.mellinger_force(ctrl(), jnp.array([100.0, -100.0, 100.0]), jnp.zeros(3, F64),
                                     jnp.zeros(3, F64), jnp.array([1.99, -1.99, 0.39]), DT)
    np.testing.assert_allclose(np.asarray(i_error), [2.0, -2.0, 0.4])     # i_range_xy, i_range_z


def test_thrust_is_mass_thrust_times_the_force_along_the_current_body_z():
    force = jnp.array([0.1, 0.2, 0.3], F64)
    assert float(mel.thrust_command(ctrl(), force, quat_about(0, 0.0))) == pytest.approx(
        132000.0 * 0.3)
    tilted = mel.thrust_command(ctrl(), force, quat_about(0, np.pi / 3))   # body z (0, −sin, cos)
    assert float(tilted) == pytest.approx(132000.0 * (-0.2 * np.sin(np.pi / 3) + 0.3 * 0.5))


@pytest.mark.parametrize("axis, sign", [(0, 1.0), (1, -1.0), (2, 1.0)])
def test_the_attitude_error_has_no_half_and_the_legacy_pitch_sign(axis, sign):
    """R_d = I, R a rotation by θ about one body axis: R − Rᵀ = 2 sin θ S(e): eR = 2 sin θ on
    that axis (pitch negated), where the chapter's vee(·)/2 would give sin θ."""
    theta = 0.2
    e_r = np.asarray(mel.attitude_error(jnp.eye(3, dtype=F64), quat_about(axis, theta)))
    expected = np.zeros(3)
    expected[axis] = sign * 2.0 * np.sin(theta)
    np.testing.assert_allclose(e_r, expected, atol=1e-12)


def test_the_desired_axes_follow_the_force_and_the_setpoint_yaw():
    r_d = np.asarray(mel.desired_axes(jnp.array([0.0, 0.0, 2.0], F64), jnp.asarray(90.0, F64)))
    np.testing.assert_allclose(r_d[:, 2], [0.0, 0.0, 1.0], atol=1e-12)
    np.testing.assert_allclose(r_d[:, 0], [0.0, 1.0, 0.0], atol=1e-12)   # body x along world y


def test_moments_rate_terms_and_the_yaw_negation_by_hand():
    """Body rates (0.1, 0.2, 0.3) rad/s, level on the setpoint: ew = (−0.1, +0.2, −0.3) (gyro y
    negated twice), its change over one tick ew/dt on roll and pitch: roll −20000·0.1 −
    200·50 = −12000, pitch 20000·0.2 + 200·100 = 24000, M.z = −12000·0.3, yaw = −M.z = 3600."""
    c = ctrl()
    state = zero_state()
    thrust, torques, new = mel.mellinger_step(
        c, jnp.array([0.0, 0.0, 1.0], F64), jnp.asarray(0.0, F64), jnp.array([0.0, 0.0, 1.0], F64),
        jnp.zeros(3, F64), quat_about(0, 0.0), jnp.array([0.1, 0.2, 0.3], F64), state, DT)
    assert float(thrust) == pytest.approx(132000.0 * 0.029 * GRAVITY)
    np.testing.assert_allclose(np.asarray(torques), [-12000.0, 24000.0, 3600.0], rtol=1e-9)
    np.testing.assert_allclose(np.asarray(new.prev_ew), [-0.1, 0.2], rtol=1e-12)


def test_an_attitude_error_gives_moments_clamped_at_32000_and_a_negated_yaw():
    c = ctrl()
    setpoint = jnp.array([0.0, 0.0, 1.0], F64)
    step = lambda q: mel.mellinger_step(c, setpoint, jnp.asarray(0.0, F64), setpoint,  # noqa: E731
                                        jnp.zeros(3, F64), q, jnp.zeros(3, F64), zero_state(), DT)
    _, torques, _ = step(quat_about(0, 0.1))
    assert float(torques[0]) == pytest.approx(-70000.0 * 2.0 * np.sin(0.1), rel=1e-6)
    _, torques, _ = step(quat_about(0, 0.3))       # −70000·2·sin 0.3 = −41 370: clamped
    assert float(torques[0]) == -32000.0
    _, torques, state = step(quat_about(2, 0.1))
    e_z = 2.0 * np.sin(0.1)
    assert float(state.i_error_m[2]) == pytest.approx(-e_z * DT)
    assert float(torques[2]) == pytest.approx(-(-60000.0 * e_z + 500.0 * (-e_z * DT)), rel=1e-9)


def test_at_thrust_zero_or_below_the_moments_are_zero_and_every_integral_resets():
    c = ctrl()
    state = mel.MellingerState(i_error=jnp.array([0.5, 0.5, 0.3], F64),
                               i_error_m=jnp.array([0.1, 0.1, 10.0], F64),
                               prev_ew=jnp.zeros(2, F64))
    # 5 m above the setpoint: F.z = 0.28 − 1.25·5 < 0
    thrust, torques, new = mel.mellinger_step(
        c, jnp.zeros(3, F64), jnp.asarray(0.0, F64), jnp.array([0.0, 0.0, 5.0], F64),
        jnp.zeros(3, F64), quat_about(0, 0.2), jnp.array([1.0, 0.0, 0.0], F64), state, DT)
    assert float(thrust) < 0
    np.testing.assert_array_equal(np.asarray(torques), np.zeros(3))
    np.testing.assert_array_equal(np.asarray(new.i_error), np.zeros(3))
    np.testing.assert_array_equal(np.asarray(new.i_error_m), np.zeros(3))


@pytest.mark.parametrize("rates, axis, sign", [
    ((1.0, 0.0, 0.0), 1, -1),      # a roll rate is damped: −τx
    ((0.0, 1.0, 0.0), 2, -1),      # a pitch rate: −τy (through the legacy pitch sign)
    ((0.0, 0.0, 1.0), 3, -1),      # a yaw rate: −τz (through the negated yaw command)
])
def test_a_body_rate_is_damped_by_a_body_torque_of_the_opposite_sign(rates, axis, sign):
    v, c = crazyflie(F64, thrust_to_weight=2.0), ctrl()
    torques = mel.moments(c, jnp.zeros(3, F64), mel.rate_error(jnp.asarray(rates, F64)),
                          zero_state(), DT)[0] * jnp.array([1.0, 1.0, -1.0])
    pwm = fw.power_distribution(c, jnp.asarray(40000.0, F64), torques)
    wrench = np.asarray(wrench_from_thrusts(v, fw.pwm_rotor_thrusts(v, c, pwm)))
    others = [i for i in (1, 2, 3) if i != axis]
    assert sign * wrench[axis] > 1e-4 * wrench[0]
    assert np.all(np.abs(wrench[others]) < 1e-9)


def test_parameters_by_firmware_name_and_the_closest_match_for_an_unknown_one():
    c = fw.with_parameters(ctrl(), {"ctrlMel.kp_xy": 0.5, "ctrlMel.massThrust": 1e5})
    assert float(c.kp_xy) == 0.5 and float(c.mass_thrust) == 1e5
    with pytest.raises(DcjaxError, match="unknown crazyflie_mellinger parameter 'ctrlMel.kpxy'; "
                                         "did you mean 'ctrlMel.kp_xy'"):
        fw.with_parameters(ctrl(), {"ctrlMel.kpxy": 0.5})
    with pytest.raises(DcjaxError, match="crazyflie_mellinger has no field"):
        mel.crazyflie_mellinger(F64, kp=1.0)


def test_a_hover_whose_z_integral_saturates_sags_by_the_closed_form():
    """Thrust to weight 1.6: the plant hovers at more counts than massThrust·(m_fw·g +
    ki_z·i_range_z) gives, so ∫e_z sits at its clamp and the vehicle settles below the setpoint
    by e_z = (hover/massThrust − m_fw·g − ki_z·i_range_z)/kp_z."""
    v, c = crazyflie(F64, thrust_to_weight=1.6), ctrl()
    counts = fw.hover_counts(v, c)
    assert float(mel.hover_integral(c, counts)) == pytest.approx(0.4)      # saturated
    sag = float(mel.hover_sag(c, counts))
    assert sag == pytest.approx((float(counts) / 132000.0 - 0.029 * GRAVITY - 0.05 * 0.4) / 1.25)
    assert 0.01 < sag < 0.3
    metrics, trace = simulate_trace(v, c, hover(dtype=F64), SimConfig(duration=6.0,
                                                                       dtype="float64"))
    height_error = float(trace.pos_d[-1, 2] - trace.pos[-1, 2])
    assert height_error == pytest.approx(sag, abs=SAG_TOL_M)
    np.testing.assert_allclose(np.asarray(trace.pos[-1, :2]), [0.0, 0.0], atol=1e-9)
