"""Each stage law of the chapter against values computed by hand (docs/model.md §4).

Every input is a round number so the expected value can be checked on paper; the numbers in
the comments are that arithmetic. float64 throughout, so the comparison is exact up to the
last bits.
"""

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest

import dcjax
from dcjax.model.attitude import AttitudeCommand
from dcjax.model.controllers import lowpass_gain
from dcjax.model.dynamics import RigidBodyState
from dcjax.model.mixer import MixerState, mix
from dcjax.model.position import compensated_force, desired_force
from dcjax.model.rate import RateState, rate_control
from dcjax.model.trajectory import Reference
from dcjax.model.vehicle import allocation_inverse, max_rotor_thrust, scale_delays

# float64 arithmetic on numbers of a few digits: only the last bits may differ.
EXACT = dict(rtol=1e-12, atol=1e-15)
F64 = jnp.float64


def _vec(*x):
    return jnp.asarray(x, F64)


def _reference(acc=(0.0, 0.0, 0.0)):
    z = _vec(0.0, 0.0, 0.0)
    return Reference(pos=z, vel=z, acc=_vec(*acc), jerk=z, snap=z, yaw=jnp.asarray(0.0, F64),
                     yaw_rate=jnp.asarray(0.0, F64), yaw_acc=jnp.asarray(0.0, F64))


def _body(pos=(0.0, 0.0, 0.0), vel=(0.0, 0.0, 0.0), quat=(1.0, 0.0, 0.0, 0.0),
          omega_b=(0.0, 0.0, 0.0)):
    return RigidBodyState(pos=_vec(*pos), vel=_vec(*vel), quat=_vec(*quat), omega_b=_vec(*omega_b))


def _controller(**values):
    veh = dcjax.intel_aero(dtype=F64)
    ctrl = dcjax.casc_pid(veh, dtype=F64)
    return dataclasses.replace(ctrl, **{k: jnp.asarray(v, F64) for k, v in values.items()})


def test_desired_force_is_the_chapter_law_with_its_gains_folded():
    """f̄ = m(g ẑ + p̈_d − K_vK_p p̃ − (K_p + K_v) ṽ − K_I ∫p̃) (5.9)/(5.18), m = 2.4 kg."""
    veh = dcjax.intel_aero(dtype=F64)
    ctrl = _controller(kp=2.0, kv=4.0, ki=0.3)            # K_P = 8, K_D = 6
    force = desired_force(veh, ctrl, _reference(acc=(0.5, 0.0, 0.0)),
                          _body(pos=(0.1, 0.0, 0.0), vel=(0.0, 0.2, 0.0)), _vec(0.0, 0.0, 0.1))
    # x: 2.4 (0.5 − 8·0.1) = −0.72; y: 2.4 (−6·0.2) = −2.88; z: 2.4 (9.81 − 0.3·0.1) = 23.472
    np.testing.assert_allclose(force, [-0.72, -2.88, 23.472], **EXACT)


def test_desired_force_on_the_reference_is_m_times_acceleration_minus_gravity():
    veh = dcjax.crazyflie(dtype=F64)
    ctrl = _controller()
    force = desired_force(veh, ctrl, _reference(acc=(1.0, -2.0, 0.5)), _body(), _vec(0, 0, 0))
    np.testing.assert_allclose(force, 0.033 * np.array([1.0, -2.0, 0.5 + 9.81]), **EXACT)


def test_position_lead_5_14_with_R_identity_and_a_roll_of_90_degrees():
    """f_d = f̄ + R diag(τ_xy, τ_xy, τ_z) Rᵀ ḟ̄ with τ = 1/λ + Δ_f:
    λ = (10, 20) 1/s and Δ_f = 20 ms give τ_xy = 0.12 s, τ_z = 0.07 s."""
    ctrl = _controller(pos_dc=1.0, comp_lambda_f=(10.0, 20.0), comp_delta_f=0.02)
    force, rate = _vec(1.0, 2.0, 3.0), _vec(10.0, -10.0, 5.0)
    identity = jnp.eye(3, dtype=F64)
    # (1 + 0.12·10, 2 − 0.12·10, 3 + 0.07·5)
    np.testing.assert_allclose(compensated_force(ctrl, force, rate, identity), [2.2, 0.8, 3.35],
                               **EXACT)
    # rolled 90° about x: the body z axis is world −y, so world y takes τ_z and z takes τ_xy:
    # (1 + 0.12·10, 2 − 0.07·10, 3 + 0.12·5)
    roll = jnp.asarray([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]], F64)
    np.testing.assert_allclose(compensated_force(ctrl, force, rate, roll), [2.2, 1.3, 3.6],
                               **EXACT)
    off = dataclasses.replace(ctrl, pos_dc=jnp.asarray(0.0, F64))
    np.testing.assert_allclose(compensated_force(off, force, rate, roll), force, **EXACT)


def _hover_command(force_z, rate_z):
    z = _vec(0.0, 0.0, 0.0)
    return AttitudeCommand(force_d=_vec(0.0, 0.0, force_z), force_rate=_vec(0.0, 0.0, rate_z),
                           err_q0=jnp.asarray(1.0, F64), err_qv=z, omega_ff=z, omega_dot_ff=z)


@pytest.mark.parametrize("mixer_dc", [0.0, 1.0])
def test_mixer_5_17_off_is_clipped_allocation_inverse_and_on_adds_the_rotor_lead(mixer_dc):
    """Level, no torque: u = (T + τ_η Ṫ)/4 per rotor; with λ_η = 20 1/s and Δ_η = 2 ms,
    τ_η = 52 ms, so T = 0.3 N, Ṫ = 1 N/s give (0.3 + 0.052)/4 = 0.088 N (0.075 N with it off),
    below the Crazyflie's η_max of 0.114 N."""
    veh = dcjax.crazyflie(dtype=F64)
    ctrl = _controller(mixer_dc=mixer_dc, comp_lambda_eta=20.0, comp_delta_eta=0.002)
    state = MixerState(prev_torque=_vec(0.0, 0.0, 0.0), torque_rate=_vec(0.0, 0.0, 0.0))
    u, _ = mix(ctrl, _hover_command(0.3, 1.0), _vec(1.0, 0.0, 0.0, 0.0), _vec(0.0, 0.0, 0.0),
               allocation_inverse(veh), max_rotor_thrust(veh), state, 0.002)
    np.testing.assert_allclose(u, np.full(4, 0.088 if mixer_dc else 0.075), **EXACT)


def test_mixer_clips_each_rotor_to_zero_and_its_limit():
    """η_max = TW·m·g/4 = 1.41·0.033·9.81/4 = 0.114115 N for the Crazyflie."""
    veh = dcjax.crazyflie(dtype=F64)
    ctrl = _controller(mixer_dc=0.0)
    state = MixerState(prev_torque=_vec(0.0, 0.0, 0.0), torque_rate=_vec(0.0, 0.0, 0.0))
    eta_max = max_rotor_thrust(veh)
    np.testing.assert_allclose(eta_max, 1.41 * 0.033 * 9.81 / 4.0, **EXACT)
    args = (_vec(1.0, 0.0, 0.0, 0.0), _vec(0.0, 0.0, 0.0), allocation_inverse(veh), eta_max,
            state, 0.002)
    high, _ = mix(ctrl, _hover_command(10.0, 0.0), *args)
    low, _ = mix(ctrl, _hover_command(-1.0, 0.0), *args)
    np.testing.assert_allclose(high, np.full(4, float(eta_max)), **EXACT)
    np.testing.assert_allclose(low, np.zeros(4), **EXACT)


def test_regulation_rate_law_5_19_by_hand():
    """s = 0: ω_r = −K_q q̃_v, τ = −K_ω ω̃ − K_Dω dω̃/dt − K_Iω ∫ω̃. K_q = 20, q̃_v = (0.01, 0, 0)
    → ω_r = (−0.2, 0, 0); ω = (0.1, 0, 0) → ω̃ = 0.3 rad/s, dω̃/dt = 0.3/0.002 = 150 rad/s²,
    ∫ω̃ = 0.3·0.002 = 6e-4 rad; with K_ω = 1e-3, K_Dω = 1e-5, K_Iω = 0.05:
    τ_x = −3e-4 − 1.5e-3 − 3e-5 = −1.83e-3 N m."""
    veh = dcjax.crazyflie(dtype=F64)
    ctrl = _controller(use_flatness=0.0, kq=20.0, k_omega=(1e-3,) * 3, kd_omega=(1e-5,) * 3,
                       ki_omega=(0.05,) * 3)
    z = _vec(0.0, 0.0, 0.0)
    cmd = AttitudeCommand(force_d=z, force_rate=z, err_q0=jnp.asarray(1.0, F64),
                          err_qv=_vec(0.01, 0.0, 0.0), omega_ff=_vec(5.0, 5.0, 5.0),
                          omega_dot_ff=_vec(9.0, 9.0, 9.0))    # ignored with s = 0
    torque, state = rate_control(veh, ctrl, cmd, _vec(0.1, 0.0, 0.0),
                                 RateState(integral=z, prev_err=z), 0.002)
    np.testing.assert_allclose(torque, [-1.83e-3, 0.0, 0.0], **EXACT)
    np.testing.assert_allclose(state.integral, [6e-4, 0.0, 0.0], **EXACT)
    np.testing.assert_allclose(state.prev_err, [0.3, 0.0, 0.0], **EXACT)


def test_delay_scale_multiplies_both_delays_and_the_motor_time_constant():
    """Crazyflie ×2.5: Δ_f 10 → 25 ms, Δ_η 2 → 5 ms, 1/λ_η 50 → 125 ms (λ_η 20 → 8 1/s)."""
    scaled = scale_delays(dcjax.crazyflie(dtype=F64), 2.5)
    np.testing.assert_allclose([scaled.position_delay, scaled.mixer_delay, scaled.motor_gain],
                               [0.025, 0.005, 8.0], **EXACT)


def test_lowpass_gain_of_the_derivative_filters():
    """α = 1 − e^(−dt/τ): τ = 0 is no filter (α = 1); τ = dt gives 1 − 1/e."""
    np.testing.assert_allclose(lowpass_gain(jnp.asarray(0.0, F64), 0.002), 1.0, **EXACT)
    np.testing.assert_allclose(lowpass_gain(jnp.asarray(0.002, F64), 0.002), 1.0 - np.exp(-1.0),
                               **EXACT)
