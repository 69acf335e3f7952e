"""The Crazyflie firmware's PID cascade: each stage against hand-computed values, the sign chain
from a rate demand to the body torque, and the cascade flown in the closed loop (a hover, the
lag of a slow circle against the linear cascade, a vmapped batch against single rollouts,
gradients against finite differences)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dcjax.errors import DcjaxError
from dcjax.model import crazyflie_pid as fw
from dcjax.model.trajectory import circle, hover
from dcjax.model.vehicle import GRAVITY, crazyflie, wrench_from_thrusts
from dcjax.sim.api import rollout_batch, simulate
from dcjax.sim.clock import SimConfig, capacities_for_all
from dcjax.sim.closed_loop import rollout, rollout_trace, stack

F64 = jnp.float64


@pytest.fixture(autouse=True)
def _x64():
    with jax.enable_x64(True):
        yield


def ctrl(**kw):
    return fw.crazyflie_pid(F64, **kw)


def plant():
    """The Crazyflie preset with thrust to weight 2: its η_max at full PWM lets the firmware's
    compensated counts hover it (the preset's 1.41 cannot: docs/model.md §4b)."""
    return crazyflie(F64, thrust_to_weight=2.0)


def position_tick(c, setpoint, pos, vel=(0.0, 0.0, 0.0), yaw=0.0):
    state = fw.PositionLoopState(pos=fw.pid_zero(3, F64), vel=fw.pid_zero(3, F64))
    return fw.position_velocity(c, jnp.asarray(setpoint, F64), jnp.asarray(pos, F64),
                                jnp.asarray(vel, F64), jnp.asarray(yaw, F64), state, 100.0)


def test_the_velocity_setpoint_is_capped_at_1_1_times_vel_max_and_the_tilt_at_r_p_limit():
    """10 m off in x and y: the position PIDs ask 2·10 m/s and are capped at 1.1 m/s (the
    velocity PIDs' desired value, their error here); the velocity PIDs then ask 25·1.1 + ki
    terms ≈ 27.5° and are capped at 1.1·20 = 22°, then at ±20°: pitch −20 (legacy sign: nose
    down, to accelerate +x) and roll −20 (to accelerate +y)."""
    out, state = position_tick(ctrl(), (10.0, 10.0, 1.0), (0.0, 0.0, 1.0))
    np.testing.assert_allclose(np.asarray(state.vel.prev_error)[:2], [1.1, 1.1], rtol=1e-12)
    roll, pitch, _ = np.asarray(out)
    assert roll == pytest.approx(-20.0) and pitch == pytest.approx(-20.0)
    out, state = position_tick(ctrl(**{"vel_max": [0.5, 0.5, 0.2]}), (10.0, -10.0, 10.0),
                               (0.0, 0.0, 1.0))
    np.testing.assert_allclose(np.asarray(state.vel.prev_error), [0.55, -0.55, 0.55],
                               rtol=1e-12)                 # z: at least 0.5 m/s, × 1.1


def test_thrust_is_the_base_on_the_setpoint_and_the_minimum_far_above_it():
    out, _ = position_tick(ctrl(), (0.0, 0.0, 1.0), (0.0, 0.0, 1.0))
    assert float(out[2]) == pytest.approx(36000.0)
    # 10 m above: vz setpoint −1.1, vz PID −25·1.1 − 15·0.011 = −27.665 → 8335 counts < 20000
    out, _ = position_tick(ctrl(), (0.0, 0.0, 1.0), (0.0, 0.0, 11.0))
    assert float(out[2]) == pytest.approx(20000.0)
    out, _ = position_tick(ctrl(), (0.0, 0.0, 11.0), (0.0, 0.0, 1.0))
    assert float(out[2]) == pytest.approx(36000.0 + 1000.0 * (25.0 * 1.1 + 15.0 * 1.1 * 0.01))


def test_the_position_loop_works_in_the_body_yaw_frame():
    np.testing.assert_allclose(np.asarray(fw.to_body_yaw(jnp.array([1.0, 0.0, 0.3]), 90.0)),
                               [0.0, -1.0, 0.3], atol=1e-12)
    # facing +y (yaw 90°), a setpoint 10 m ahead in world y is ahead in body x: pitch, not roll
    out, _ = position_tick(ctrl(), (0.0, 10.0, 1.0), (0.0, 0.0, 1.0), yaw=90.0)
    roll, pitch, _ = np.asarray(out)
    assert pitch == pytest.approx(-20.0) and abs(roll) < 1e-9


def test_integral_limits_hold_and_the_rate_output_saturates_at_int16():
    c = ctrl()
    state = fw.pid_zero(3, F64)
    desired = jnp.array([10.0, 0.0, 0.0], F64)      # a held 10° roll error, 2 s at 500 Hz
    for _ in range(1000):
        rates, state = fw.attitude_rates(c, desired, jnp.array([1.0, 0.0, 0.0, 0.0], F64), state,
                                         500.0)
    assert float(state.integ[0]) == pytest.approx(20.0)           # PID_ROLL_INTEGRATION_LIMIT
    assert float(rates[0]) == pytest.approx(6.0 * 10.0 + 3.0 * 20.0)
    state = fw.pid_zero(3, F64)
    for _ in range(200):
        out, state = fw.rate_torques(c, jnp.array([100.0, 0.0, 0.0], F64), jnp.zeros(3, F64),
                                     state, 500.0)
    assert float(state.integ[0]) == pytest.approx(33.3)           # PID_ROLL_RATE_INTEGRATION_LIMIT
    assert float(out[0]) == 32767.0                  # 250·100 + 500·33.3 = 41650 → int16 max


def test_the_yaw_error_is_wrapped_into_plus_minus_180_degrees():
    c = ctrl()
    yaw_m179 = jnp.array([np.cos(np.radians(-179.0) / 2), 0.0, 0.0, np.sin(np.radians(-179.0) / 2)])
    rates, state = fw.attitude_rates(c, jnp.array([0.0, 0.0, 179.0], F64), yaw_m179,
                                     fw.pid_zero(3, F64), 500.0)
    assert float(state.prev_error[2]) == pytest.approx(-2.0)
    expected = 6.0 * -2.0 + 1.0 * (-2.0 / 500.0) + 0.35 * (-2.0 * 500.0)
    assert float(rates[2]) == pytest.approx(expected)


def test_power_distribution_mixes_caps_and_floors():
    off = ctrl(battery_compensation=0.0)
    pwm = fw.power_distribution(off, jnp.asarray(65000.0, F64), jnp.array([4000.0, 0.0, 0.0]))
    # M1..M4 = 65000 − 2000, − 2000, + 2000, + 2000, all lowered by the 1465 over 65535
    np.testing.assert_allclose(np.asarray(pwm), [61535.0, 61535.0, 65535.0, 65535.0])
    pwm = fw.power_distribution(off, jnp.asarray(1000.0, F64), jnp.array([0.0, 4000.0, 0.0]))
    np.testing.assert_allclose(np.asarray(pwm), [3000.0, 0.0, 0.0, 3000.0])
    pwm = fw.power_distribution(off, jnp.asarray(30000.0, F64), jnp.array([0.0, 0.0, 500.0]))
    np.testing.assert_allclose(np.asarray(pwm), [30500.0, 29500.0, 30500.0, 29500.0])


def test_battery_compensation_asks_the_motor_voltage_of_the_requested_grams():
    """36000 counts = 32.959 g → −0.0006239·32.959² + 0.088·32.959 = 2.2227 V → at 3.9 V a PWM
    of 65535·2.2227/3.9 = 37350; a fuller battery needs a smaller duty."""
    counts = jnp.array([20000.0, 36000.0, 50000.0, 60000.0], F64)
    pwm = np.asarray(fw.battery_compensated(ctrl(vbat=3.9), counts))
    grams = 36000.0 / 65536.0 * 60.0
    volts = -0.0006239 * grams ** 2 + 0.088 * grams
    assert pwm[1] == pytest.approx(65535.0 * volts / 3.9, rel=1e-12)
    assert pwm[1] == pytest.approx(37350.0, abs=1.0)
    assert np.all(np.diff(pwm) > 0)
    assert np.all(np.asarray(fw.battery_compensated(ctrl(vbat=4.2), counts)) < pwm)
    off = np.asarray(fw.battery_compensated(ctrl(battery_compensation=0.0), counts))
    np.testing.assert_array_equal(off, np.asarray(counts))


@pytest.mark.parametrize("demand, axis, sign", [
    ((10.0, 0.0, 0.0), 1, +1),      # roll rate demand → +τx
    ((0.0, 10.0, 0.0), 2, -1),      # legacy pitch rate +: real pitch rate −, nose up → −τy
    ((0.0, 0.0, 10.0), 3, +1),      # yaw rate demand → +τz (the negated yaw command)
])
def test_a_rate_demand_gives_the_body_torque_of_its_sign_through_the_motors(demand, axis, sign):
    v, c = plant(), ctrl()
    torques, _ = fw.rate_torques(c, jnp.asarray(demand, F64), jnp.zeros(3, F64),
                                 fw.pid_zero(3, F64), 500.0)
    pwm = fw.power_distribution(c, jnp.asarray(40000.0, F64), torques)
    wrench = np.asarray(wrench_from_thrusts(v, fw.pwm_rotor_thrusts(v, c, pwm)))
    others = [i for i in (1, 2, 3) if i != axis]
    assert sign * wrench[axis] > 1e-4 * wrench[0]
    assert np.all(np.abs(wrench[others]) < 1e-9)


def test_hover_counts_carry_the_weight():
    v, c = plant(), ctrl()
    counts = fw.hover_counts(v, c)
    pwm = fw.power_distribution(c, counts, jnp.zeros(3, F64))
    assert float(jnp.sum(fw.pwm_rotor_thrusts(v, c, pwm))) == pytest.approx(
        float(v.mass) * GRAVITY, rel=1e-9)


def test_unknown_parameter_names_the_closest_and_known_ones_set_their_axis():
    c = fw.with_parameters(ctrl(), {"posCtlPid.yKp": 2.5, "pid_rate.yaw_ki": 20.0,
                                    "posCtlPid.thrustBase": 38000})
    assert np.asarray(c.pos_kp).tolist() == [2.0, 2.5, 2.0]
    assert float(c.rate_ki[2]) == 20.0 and float(c.thrust_base) == 38000.0
    with pytest.raises(DcjaxError, match="unknown crazyflie_pid parameter 'posCtlPid.xkp'; did "
                                         "you mean 'posCtlPid.xKp'"):
        fw.with_parameters(ctrl(), {"posCtlPid.xkp": 2.0})
    with pytest.raises(DcjaxError, match="expected a finite number"):
        fw.with_parameters(ctrl(), {"posCtlPid.xKp": float("nan")})


def test_bad_values_are_refused_at_the_api():
    with pytest.raises(DcjaxError, match="crazyflie_pid.thrust_base .* must lie in"):
        simulate(plant(), ctrl(thrust_base=70000.0), hover(dtype=F64),
                 SimConfig(duration=0.1, dtype="float64"))
    with pytest.raises(DcjaxError, match="below half the position loop"):
        simulate(plant(), ctrl(vel_filter_hz=[60.0, 20.0]), hover(dtype=F64),
                 SimConfig(duration=0.1, dtype="float64"))


def _config(duration, vehicles):
    return capacities_for_all(vehicles, SimConfig(duration=duration, dtype="float64"))


def test_the_cascade_holds_a_hover_it_starts_in():
    v = plant()
    m = simulate(v, ctrl(), hover(dtype=F64), _config(3.0, [v]))
    assert float(m.rmse) < 1e-4 and not bool(m.diverged)


def test_a_slow_circle_lags_as_the_linear_cascade_predicts():
    """r = 0.5 m, period 8 s (0.39 m/s: under every cap). The position and velocity PIDs with
    the attitude loop taken as ideal are linear: v̇ = g·(π/180)·(kv e_v + ki ∫e_v), v_sp = kp e_p.
    The predicted error amplitude |1 − H(jω)|·r, against the last period's flown error."""
    v = plant()
    traj = circle(radius=0.5, period=8.0, altitude=1.0, dtype=F64)
    _, tr = jax.jit(rollout_trace, static_argnames="config")(v, ctrl(), traj,
                                                             config=_config(16.0, [v]))
    err = np.linalg.norm(np.asarray(tr.pos - tr.pos_d)[-8000:, :2], axis=1)
    w = 2.0 * np.pi / 8.0
    s = 1j * w
    k_a = GRAVITY * np.pi / 180.0
    vel_loop = k_a * (25.0 + 1.0 / s) / s            # v / e_v
    h = 2.0 * vel_loop / (s * (1.0 + vel_loop) + 2.0 * vel_loop)
    expected = abs(1.0 - h) * 0.5
    assert np.mean(err) == pytest.approx(expected, rel=0.15)
    assert np.std(err) < 0.1 * np.mean(err)              # a steady lag on a circle


def test_a_vmapped_batch_equals_single_rollouts_and_gradients_match_finite_differences():
    v = plant()
    traj = circle(radius=0.5, period=8.0, altitude=1.0, dtype=F64)
    config = _config(2.0, [v])
    ctrls = [ctrl(), ctrl(pos_kp=[2.5, 2.5, 2.0]), ctrl(vel_kp=[20.0, 20.0, 25.0])]
    batch = rollout_batch(stack([v] * 3), stack(ctrls), stack([traj] * 3), config)
    single = jax.jit(rollout, static_argnames="config")
    singles = [float(single(v, c, traj, config=config).rmse) for c in ctrls]
    np.testing.assert_allclose(np.asarray(batch.rmse), singles, rtol=1e-10)
    assert len(set(np.round(singles, 6))) == 3

    def rmse_at(kp):
        return rollout(v, dataclasses.replace(ctrl(), pos_kp=jnp.array([kp, kp, 2.0])), traj,
                       config).rmse
    # not jit(grad): under the suite's --xla_backend_optimization_level=0 that one program
    # returns NaN (at XLA's default level it equals this gradient to 1e-15)
    grad = float(jax.grad(rmse_at)(2.0))
    h = 1e-4
    at = jax.jit(rmse_at)
    fd = (float(at(2.0 + h)) - float(at(2.0 - h))) / (2.0 * h)
    assert grad == pytest.approx(fd, rel=1e-4)
    assert grad < 0                              # a stiffer position loop lags less


def test_the_compensation_keeps_rising_above_full_scale():
    """Up to 65535 counts (60 g) the motors.c quadratic; above, its tangent there: the voltage
    asked keeps rising with the thrust asked (the quadratic alone would turn over at 70.5 g)."""
    counts = jnp.linspace(0.0, 120000.0, 241, dtype=F64)
    volts = np.asarray(fw.motor_voltage(counts))
    grams = np.asarray(counts) / 65536.0 * 60.0
    within = grams <= 60.0
    np.testing.assert_allclose(volts[within], -0.0006239 * grams[within] ** 2
                               + 0.088 * grams[within], rtol=1e-12)
    assert np.all(np.diff(volts) > 0)
    slope = 0.088 - 2 * 0.0006239 * 60.0
    assert float(fw.motor_voltage(jnp.asarray(65536.0 * 1.5, F64))) == pytest.approx(
        -0.0006239 * 3600 + 0.088 * 60 + slope * 30.0, rel=1e-12)
