"""Identification: the multiple-shooting model against the closed loop it borrows from,
gradients against finite differences, recovery of known plants from synthetic 100 Hz logs."""

import dataclasses
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dcjax.commands.identify import identify, parse_identify
from dcjax.errors import DcjaxError
from dcjax.model.controllers import controller, known_compensation
from dcjax.model.dynamics import flapping_torque
from dcjax.model.trajectory import figure_eight
from dcjax.model.vehicle import crazyflie
from dcjax.sim.clock import SimConfig, capacities_for_all
from dcjax.sim.closed_loop import rollout_trace
from dcjax.sysid import shooting
from dcjax.sysid.fit import (
    drag_estimate,
    grid_program,
    hover_scale,
    identify_each,
    make_programs,
    theta_at,
)
from dcjax.sysid.synthetic import (
    band_limited_noise,
    firmware_lowpass,
    micro_sd_log,
    synthetic_log,
)

DATA = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "data")
EXCERPTS = [os.path.join(DATA, "nanobench_B2_circle_fast_rep1_excerpt.csv"),
            os.path.join(DATA, "nanobench_B3_figure8_fast_rep1_excerpt.csv")]


@pytest.fixture(scope="module")
def excited_trace():
    """A 1.5 s Comb. DC flight with a fractional Δ_η and mixer excitation (float64)."""
    v = crazyflie(jnp.float64, mixer_delay=0.0073, motor_gain=50.0)
    config = capacities_for_all([v], SimConfig(duration=1.5, dtype="float64"))
    ctrl = known_compensation(controller("comb_dc", v), v)
    signal = 0.1 * 0.081 * band_limited_noise(np.random.default_rng(0), 750, 4, 0.002, 15.0)
    _, trace = jax.jit(rollout_trace, static_argnames="config")(
        v, ctrl, figure_eight(dtype=jnp.float64), config=config, excitation=jnp.asarray(signal))
    return v, jax.tree.map(np.asarray, trace)


def test_actuator_model_reproduces_the_closed_loops_rotor_thrusts(excited_trace):
    """The shift + associative scan gives the ring buffer + sub-step switch's η exactly once the
    delay line's different pre-t=0 history has decayed (e^{-50·0.6} ≈ 1e-13)."""
    v, tr = excited_trace
    _, _, eta_end = jax.jit(shooting.actuator_thrusts, static_argnums=3)(
        jnp.asarray(tr.command), v.mixer_delay, v.motor_gain, 1e-3)
    err = np.abs(np.asarray(eta_end) - tr.eta)
    assert np.max(err[600:]) < 1e-10
    assert np.max(err[:20]) > 1e-6          # the comparison can fail: the starts differ


def test_window_rates_reproduce_the_closed_loops_body_rates(excited_trace):
    v, tr = excited_trace
    start, mid, end = (np.asarray(x) for x in jax.jit(shooting.actuator_thrusts, static_argnums=3)(
        jnp.asarray(tr.command), v.mixer_delay, v.motor_gain, 1e-3))
    k0, steps = 900, 200
    rates = jax.jit(shooting.window_rates, static_argnums=6)(v, jnp.asarray(tr.omega_b[k0 - 1]), jnp.asarray(tr.quat[k0 - 1]),
                               start[k0:k0 + steps], mid[k0:k0 + steps], end[k0:k0 + steps], 1e-3)
    assert np.max(np.abs(np.asarray(rates)[1:] - tr.omega_b[k0:k0 + steps])) < 1e-9
    assert np.max(np.abs(tr.omega_b[k0:k0 + steps])) > 0.1   # the window does rotate


def test_a_held_torque_spins_the_window_up_at_torque_over_inertia():
    """Equal rotor thrusts from rest and a held roll torque τ (the flapping moment's path into
    the rigid body): ω_x(t) = τ·t / J_xx exactly (ω stays on x, so ω × Jω = 0)."""
    v = crazyflie(jnp.float64)
    eta = jnp.full((40, 4), 0.08)
    torque = flapping_torque(3e-4, jnp.array([0.0, 0.5, 0.0]))   # moving left: roll +
    assert np.allclose(np.asarray(torque), [1.5e-4, 0.0, 0.0])
    rates = jax.jit(shooting.window_rates, static_argnums=6)(
        v, jnp.zeros(3), jnp.array([1.0, 0.0, 0.0, 0.0]), eta, eta, eta, 1e-3, torque)
    t = 1e-3 * np.arange(41)
    np.testing.assert_allclose(np.asarray(rates)[:, 0], 1.5e-4 * t / float(v.inertia[0]),
                               rtol=1e-12, atol=1e-15)
    assert np.max(np.abs(np.asarray(rates)[:, 1:])) < 1e-15
    backwards = flapping_torque(3e-4, jnp.array([1.0, 0.0, 0.0]))  # moving forward
    assert np.allclose(np.asarray(backwards), [0.0, -3e-4, 0.0])        # pitch nose up


def test_command_map_inverse_round_trips():
    coeffs = shooting.COMMAND_MAPS["forster2015"]["coefficients"]
    pwm = np.array([[20000.0, 35000.0, 50000.0, 65000.0]])
    vbat = np.array([3.6])
    thrust = np.asarray(shooting.rotor_thrust(pwm, vbat, coeffs, 3.7, 0.7))
    assert np.allclose(shooting.command_for_thrust(thrust, vbat, coeffs, 3.7, 0.7), pwm, rtol=1e-9)


def _spec(names, free=None, **model):
    raw = {"name": "t", "logs": {"train": names}, **({"free": free} if free else {}),
           "model": {"window": 0.05, "stride": 0.05, **model},
           "fit": {"steps": 100, "learning_rate": 0.05,
                   "grid": {"mixer_delay": {"start": 0.0, "stop": 0.03, "num": 7},
                            "motor_time_constant": {"start": 0.015, "stop": 0.12, "num": 7,
                                                    "log": True}}}}
    return parse_identify(raw)


TRUTHS = [(0.0, 0.020), (0.0, 0.080), (0.020, 0.020), (0.020, 0.080), (0.010, 0.050)]


@pytest.fixture(scope="module")
def synthetic_logs():
    logs = []
    for i, (delay, tau) in enumerate(TRUTHS):
        v = crazyflie(jnp.float64, mixer_delay=delay, motor_gain=1.0 / tau)
        logs.append(synthetic_log(v, thrust_scale=0.7, seed=i, duration=12.0,
                                  path=f"synthetic_{i}"))
    return logs


def test_gradients_match_finite_differences_in_both_modes(synthetic_logs):
    spec = _spec(["a"], free=["mixer_delay", "motor_gain", "thrust_scale", "flapping_moment",
                              "arm", "kappa"])
    win = shooting.cut_windows(synthetic_logs[4], spec.windows, spec.motor_order)
    data = jax.tree.map(jnp.asarray, shooting.stack_windows([win]))
    norm = np.ones(4)
    theta = jnp.asarray(theta_at(spec, 0.0073, 0.045)
                        + np.array([0.0, 0.0, 0.02, 0.5, -0.1, 0.1]))
    grads = {}
    for mode in ("reverse", "forward"):
        spec_m = dataclasses.replace(spec, mode=mode)
        loss, _, _, value_and_grad = make_programs(spec_m, shooting.window_steps(win))
        grads[mode] = np.asarray(jax.jit(value_and_grad)(theta, data, norm, 0.7)[1])
    h = 1e-5
    fd = np.array([(float(loss(theta.at[i].add(h), data, norm, 0.7))
                    - float(loss(theta.at[i].add(-h), data, norm, 0.7))) / (2 * h)
                   for i in range(theta.size)])
    for mode, g in grads.items():
        assert np.allclose(g, fd, rtol=1e-4, atol=1e-7), (mode, g, fd)
    assert np.all(np.abs(fd) > 1e-4)        # every coordinate moves the loss


def test_identification_loss_has_no_kink_at_a_whole_tick(synthetic_logs):
    """The identification model reads Δ_η with exact arrival (a switch σ into the tick), so its
    loss is smooth across whole ticks: the one-sided derivatives at Δ_η = 10 ms agree to 1e-3
    relative (measured 7e-6; the closed loop's interpolated read jumps ~6 % there).
    benchmarks/identify_kinks.py also fits from 16 starts: all end at 10.03-10.06 ms."""
    spec = _spec(["a"])
    win = shooting.cut_windows(synthetic_logs[4], spec.windows, spec.motor_order)
    data = jax.tree.map(lambda x: jnp.asarray(x)[None], win)
    loss = make_programs(spec, shooting.window_steps(win))[0]
    theta = jnp.asarray(theta_at(spec, 0.010, 0.045))
    h = jnp.asarray([1e-7, 0.0, 0.0])
    f0 = float(loss(theta, data, np.ones(4), 0.7))
    left = (f0 - float(loss(theta - h, data, np.ones(4), 0.7))) / 1e-7
    right = (float(loss(theta + h, data, np.ones(4), 0.7)) - f0) / 1e-7
    assert abs(left) > 1e-2, left                 # the delay does move the loss here
    assert abs(right - left) < 1e-3 * abs(left), (left, right)


@pytest.fixture(scope="module")
def recovered(synthetic_logs):
    """Each synthetic log (100 Hz, gyro/acc noise, 1 ms timestamp jitter, whole PWM counts, a
    draining battery) fitted alone, as `identify` fits its per-log estimates."""
    return identify_each(_spec([log.path for log in synthetic_logs]), synthetic_logs)


def test_identify_recovers_the_dead_time_motor_lag_and_thrust_scale(recovered):
    """The targets over the grid of true plants: Δ_η within 1 ms and 1/λ_η within 10 %
    (measured: 0.52 ms and 9 %, both at Δ_η = 0-20 ms, 1/λ_η = 20 ms), and the command map's
    scale within 3 % (measured 0.5 %)."""
    for (delay, tau), est in zip(TRUTHS, recovered):
        assert abs(est["mixer_delay"] - delay) < 1e-3, (delay, tau, est)
        assert abs(est["motor_time_constant"] / tau - 1.0) < 0.10, (delay, tau, est)
        assert abs(est["thrust_scale"] / 0.7 - 1.0) < 0.03, (delay, tau, est)


def test_identify_recovers_the_split_from_1khz_micro_sd_logs():
    """Logs as the micro-SD deck writes them (1 kHz, the firmware's IMU filters and the deck's
    noise, IMU and motors only) of two plants, one near the real logs' estimate: Δ_η within
    0.3 ms and 1/λ_η within 5 % (benchmarks/identify_1khz.py, six plants: 0.16 ms and 3.0 %).
    A command shift that ignored the 1 kHz sample interval put Δ_η 0.4-0.7 ms low."""
    truths = [(0.003, 0.075), (0.012, 0.040)]
    logs = [micro_sd_log(crazyflie(jnp.float64, mixer_delay=d, motor_gain=1.0 / tau),
                         thrust_scale=0.7, seed=10 + i, duration=8.0, path=f"usd_{i}")
            for i, (d, tau) in enumerate(truths)]
    assert logs[0].pos is None and logs[0].vbat is None
    assert abs(np.median(np.diff(logs[0].t)) - 1e-3) < 1e-9
    spec = _spec(["usd"], free=["mixer_delay", "motor_gain", "thrust_scale"], skip=0.0,
                 gyro_lowpass_hz=80.0, acc_lowpass_hz=30.0)
    for (delay, tau), est in zip(truths, identify_each(spec, logs)):
        assert abs(est["mixer_delay"] - delay) < 3e-4, (delay, tau, est)
        assert abs(est["motor_time_constant"] / tau - 1.0) < 0.05, (delay, tau, est)


@pytest.mark.parametrize("drag", [0.0, 0.013])
def test_the_drag_is_recovered_from_the_accelerometers_body_x_and_y(drag):
    """Synthetic 100 Hz logs whose accelerometer reads the drag −c·v in the body frame (through
    the firmware's 30 Hz filter, with noise and a draining battery): c within 3 % (none: under
    3e-4 N s/m), and the line explains the readings (r² over 0.9 with drag)."""
    v = crazyflie(jnp.float64, drag_coeff=drag)
    log = synthetic_log(v, thrust_scale=0.7, seed=3, duration=12.0, acc_lowpass_hz=30.0,
                        path="drag")
    spec = _spec(["drag"], free=["mixer_delay", "drag_coeff"])
    data = shooting.stack_windows([shooting.cut_windows(log, spec.windows, spec.motor_order)])
    fit = drag_estimate(data, [0], float(v.mass))
    if drag:
        assert fit["drag_coeff"] == pytest.approx(drag, rel=0.03), fit
        assert fit["drag_r2"] > 0.9, fit
    else:
        assert abs(fit["drag_coeff"]) < 3e-4, fit


def test_the_command_shift_is_half_the_shorter_of_the_hold_and_the_sample_interval():
    spec = shooting.WindowSpec(dt=1e-3, command_hold=2e-3)
    assert shooting.command_shift(spec, 0.01) == pytest.approx(0.5e-3)     # a 100 Hz log
    assert shooting.command_shift(spec, 0.989e-3) == 0.0                   # a 1 kHz log
    assert shooting.command_shift(spec) == pytest.approx(0.5e-3)


def test_the_profiled_bias_is_the_slope_added_to_the_measured_rates(synthetic_logs):
    """Adding β·t to every window's measured rates moves the profiled bias by exactly β, and the
    residual sums do not change (the loss cannot see a constant angular acceleration); a bias
    given instead of profiled does change them."""
    spec = _spec(["a"])
    win = shooting.cut_windows(synthetic_logs[4], spec.windows, spec.motor_order)
    beta = np.array([4.0, -12.0, 1.5])
    tilted = dataclasses.replace(win, gyro=win.gyro + beta * win.time[..., None])
    v = crazyflie(jnp.float64, mixer_delay=0.010, motor_gain=20.0)
    sums = jax.jit(shooting.residual_sums, static_argnums=(2, 4, 5))
    args = (v, 0.7, spec.cmap)
    sq0, _, b0 = sums(*args, jax.tree.map(jnp.asarray, win), spec.windows,
                      shooting.window_steps(win))
    sq1, _, b1 = sums(*args, jax.tree.map(jnp.asarray, tilted), spec.windows,
                      shooting.window_steps(win))
    np.testing.assert_allclose(np.asarray(b1) - np.asarray(b0), beta, rtol=1e-9)
    np.testing.assert_allclose(np.asarray(sq1), np.asarray(sq0), rtol=1e-8)
    sq_given, _, b_given = sums(*args, jax.tree.map(jnp.asarray, tilted), spec.windows,
                                shooting.window_steps(win), 0.0, jnp.asarray(b0))
    assert np.allclose(np.asarray(b_given), np.asarray(b0))
    assert np.all(np.asarray(sq_given)[:3] > 1.5 * np.asarray(sq0)[:3])


def test_sensor_filter_taps_equal_the_firmware_recursion():
    """The identification's FIR form of the firmware's lpf2p (a truncated impulse response,
    applied by convolution) against the biquad run sample by sample: equal to 1e-6, with the
    analog Butterworth's low-frequency delay √2/(2π fc) (2.8 ms at 80 Hz, 7.5 ms at 30 Hz)."""
    x = band_limited_noise(np.random.default_rng(1), 3000, 2, 1e-3, 40.0) + 1.5
    for cutoff in (80.0, 30.0):
        taps = shooting.lowpass_taps(cutoff, 1e-3)
        fir = np.asarray(shooting.causal_filter(jnp.asarray(x), taps,
                                             jnp.tile(x[:1], (taps.size - 1, 1))))
        iir = firmware_lowpass(x, cutoff, 1e-3)
        assert np.max(np.abs(fir - iir)) < 1e-6 * np.max(np.abs(x))
        assert np.max(np.abs(iir - x)) > 0.1          # the filter does change the signal
        expected = np.sqrt(2.0) / (2.0 * np.pi * cutoff)
        assert abs(shooting.group_delay(taps, 1e-3) / expected - 1.0) < 0.03


def test_modelled_sensor_filters_keep_their_delay_out_of_the_dead_time(synthetic_logs):
    """A log whose gyro and acc went through the Crazyflie firmware's filters (80 / 30 Hz): the
    loss over Δ_η (at the true lag and scale) has its minimum at the true 10 ms when the model
    filters its predictions the same way, and ≥ 2.5 ms later when it does not (the filters'
    delays read as dead time; fitted alone, benchmarks/identify_filters.py: +3.2 to +4.5 ms
    unmodelled, −0.01 to +0.51 ms modelled on the five plants)."""
    v = crazyflie(jnp.float64, mixer_delay=0.010, motor_gain=20.0)
    log = synthetic_log(v, thrust_scale=0.7, seed=4, duration=12.0, gyro_lowpass_hz=80.0,
                        acc_lowpass_hz=30.0, path="filtered")
    delays = np.arange(0.0, 0.0205, 0.0005)
    best = {}
    for label, model in (("modelled", {"gyro_lowpass_hz": 80.0, "acc_lowpass_hz": 30.0}),
                         ("unmodelled", {})):
        spec = _spec(["a"], **model)
        win = shooting.cut_windows(log, spec.windows, spec.motor_order)
        data = jax.tree.map(lambda x: jnp.asarray(x)[None], win)
        loss = make_programs(spec, shooting.window_steps(win))[0]
        thetas = np.stack([theta_at(spec, d, 0.05) for d in delays])
        scale0 = hover_scale(spec, jax.tree.map(lambda x: np.asarray(x)[None], win))
        surface = np.asarray(grid_program(loss)(jnp.asarray(thetas), data, np.ones(4), scale0))
        best[label] = delays[np.argmin(surface)]
    assert abs(best["modelled"] - 0.010) <= 1e-3, best
    assert best["unmodelled"] - 0.010 >= 2.5e-3, best


def test_a_log_that_never_leaves_the_ground_is_refused(tmp_path):
    spec = _spec([EXCERPTS[0]], min_altitude=50.0)
    with pytest.raises(DcjaxError, match="never climbs 50 m"):
        identify(spec, None, progress=False)


