"""Delays that behave like delays: exact arrival at a sampling consumer, exact sub-step motor
switching, agreement with interpolation at whole ticks, and gradients in Δ_η."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import dcjax
from dcjax import SimConfig
from dcjax.model.delay import (
    arrival_ticks,
    delay_line_prefill,
    delay_line_push,
    delay_line_read,
    split_delay,
)
from dcjax.model.motors import switch_decays, switched_motor_response
from dcjax.sim import runner

F64 = jnp.float64
# float64 identities (exact arrival vs interpolation at whole ticks): the two programs do the
# same arithmetic but for a factor e^{-λ·0} = 1 on an unused tap, so they agree to round-off.
IDENTITY_RTOL_F64 = 1e-12
# Central differences in float64 with h = 2e-6 s inside one tick: truncation ~h²·f''' ~1e-9.
GRAD_RTOL = 2e-4
# One-sided differences at a kink (whole ticks): truncation ~h·f''/2 relative to f', ~1e-3.
ONE_SIDED_RTOL = 2e-3
FD_H = 2e-6


@pytest.mark.parametrize("delay,expected", [(0.0, 0), (2.0, 2), (2.25, 3), (2.999, 3),
                                            (1.99999, 2), (3.00001, 3)])
def test_sampling_consumer_uses_the_first_tick_at_or_after_arrival(delay, expected):
    """An impulse sent at tick 5 arrives at 5 + delay and is read from tick ceil(5 + delay)."""
    n, cap = 30, 16

    def body(buf, xs):
        i, x = xs
        buf = delay_line_push(buf, i, x)
        return buf, delay_line_read(buf, i, arrival_ticks(jnp.asarray(delay, F64)))

    signal = jnp.zeros((n, 1), F64).at[5].set(1.0)
    out = jax.lax.scan(body, jnp.zeros((cap, 1), F64), (jnp.arange(n), signal))[1][:, 0]
    assert np.argmax(np.asarray(out)) == 5 + expected and float(np.sum(out)) == 1.0


@pytest.mark.parametrize("delay_ms", [0.0, 1.0, 2.0, 2.5, 3.3, 7.75])
def test_motor_switches_at_the_arrival_instant_inside_the_step(delay_ms):
    """A 1 N command step sent at t = 0 reaches the motors at Δ_η: η(t) = 1 - e^{-λ(t - Δ_η)}
    exactly at every physics step, whatever the fraction of a step Δ_η is (the reads and the
    switched response of `closed_loop`, which carries the start command from the last step
    instead of reading it again)."""
    lam, dt, n, r = 20.0, 1e-3, 40, 2          # λ_η, physics step, steps, steps per mixer tick
    d = jnp.asarray(delay_ms * 1e-3 / dt, F64)
    whole, frac = split_delay(d)
    start, end = (whole + 1, 0.0), (whole, 0.0)
    decays = switch_decays(jnp.asarray(lam, F64), dt, frac * dt)
    history = jnp.zeros((8, 4), F64)

    def body(carry, i):
        buf, eta = carry
        buf = jax.lax.cond(i % r == 0, lambda b: delay_line_push(b, i // r, jnp.ones(4, F64)),
                           lambda b: b, buf)
        u_s = delay_line_read(buf, i, start, r)
        u_e = delay_line_read(buf, i, end, r)
        eta = switched_motor_response(eta, u_s, u_e, decays)
        return (buf, eta), eta

    buf0 = delay_line_prefill(history, 8)
    _, eta = jax.lax.scan(body, (buf0, jnp.zeros(4, F64)), jnp.arange(n))
    t = (np.arange(n) + 1) * dt
    dead = delay_ms * 1e-3
    expected = np.where(t > dead, 1.0 - np.exp(-lam * (t - dead)), 0.0)
    np.testing.assert_allclose(np.asarray(eta)[:, 0], expected, atol=1e-12)


def test_chapter_tables_unchanged_at_whole_tick_delays():
    """The nominal delays are whole ticks (Δ_f = 5 attitude ticks, Δ_η = 2 steps on both
    presets): exact arrival and interpolation fly the chapter's experiment — 5 controllers × 2
    vehicles × 2 paths, 10 s — identically, in float64 to round-off. (float32 against float64
    is test_closed_loop's business; in float32 the two reads differ by their programs'
    round-off, measured up to 2.2e-5 relative.) The exact-read programs are the ones
    test_closed_loop's float64 check compiles (same config and batch), so the run's cache
    shares them."""
    for make in (dcjax.intel_aero, dcjax.crazyflie):
        veh = make(dtype=F64)
        ctrls = dcjax.stack([dcjax.controller(c, veh, dtype=F64) for c in dcjax.CONTROLLER_NAMES])
        n = len(dcjax.CONTROLLER_NAMES)
        for path in (dcjax.circle, dcjax.figure_eight):
            args = (dcjax.stack([veh] * n), ctrls, dcjax.stack([path(dtype=F64)] * n))
            a = dcjax.rollout_batch(*args, config=SimConfig(dtype="float64"))
            b = dcjax.rollout_batch(*args, config=SimConfig(dtype="float64",
                                                            delay_read="interpolate"))
            np.testing.assert_allclose(a.rmse, b.rmse, rtol=IDENTITY_RTOL_F64)
            np.testing.assert_allclose(a.max_err, b.max_err, rtol=IDENTITY_RTOL_F64)


def test_fractional_delays_differ_between_the_semantics():
    """Off whole ticks the two reads are different models (the test above can fail), and the
    exact read of Δ_f = 11.3 ms is Δ_f rounded up to the next attitude tick (12 ms). Batches
    padded to 10, the shape test_error_grows_smoothly compiles."""
    cfg = SimConfig(duration=2.0)
    veh = dcjax.crazyflie()
    vehicles = dcjax.stack([dcjax.crazyflie(position_delay=0.0113),
                            dcjax.crazyflie(position_delay=0.012)])
    args = (vehicles, dcjax.stack([dcjax.diff_flat(veh)] * 2),
            dcjax.stack([dcjax.figure_eight()] * 2))
    exact = runner.run_batch(*args, cfg, pad_to=10)
    interp = runner.run_batch(*args, SimConfig(duration=2.0, delay_read="interpolate"),
                              pad_to=10)
    assert exact.rmse[0] != pytest.approx(interp.rmse[0], rel=1e-3)
    assert exact.rmse[0] == pytest.approx(exact.rmse[1], rel=1e-6)


@functools.lru_cache(maxsize=None)
def _mixer_delay_programs():
    """RMSE(Δ_η) and its forward-mode derivative, compiled once (one program) for all cases."""
    cfg = SimConfig(duration=1.0, dtype="float64")
    base = dcjax.crazyflie(dtype=F64)
    ctrl, path = dcjax.comb_dc(base, dtype=F64), dcjax.figure_eight(dtype=F64)

    def f(d):
        return dcjax.rollout(dataclasses.replace(base, mixer_delay=d), ctrl, path, cfg).rmse

    jvp = jax.jit(lambda x: jax.jvp(f, (x,), (jnp.ones_like(x),)))     # (value, derivative)
    return (lambda x: jvp(x)[0]), (lambda x: jvp(x)[1])


@pytest.mark.parametrize("delay_ms", [1.6, 2.0, 2.5, 3.0, 3.7])
def test_gradient_in_mixer_delay_matches_finite_differences_across_whole_ticks(delay_ms):
    """d RMSE / d Δ_η exists with exact sub-step switching (forward mode, as tune and identify
    use it), equals central differences inside a tick, and at a whole tick the right-hand
    difference."""
    f, jvp = _mixer_delay_programs()
    d = jnp.asarray(delay_ms * 1e-3, F64)
    fwd = float(jvp(d))
    whole_tick = abs(delay_ms - round(delay_ms)) < 1e-9
    if whole_tick:       # a kink: the gradient is the right-hand derivative
        fd = (float(f(d + FD_H)) - float(f(d))) / FD_H
        tol = ONE_SIDED_RTOL
    else:
        fd = (float(f(d + FD_H)) - float(f(d - FD_H))) / (2 * FD_H)
        tol = GRAD_RTOL
    assert fwd == pytest.approx(fd, rel=tol), (fwd, fd)
    assert abs(fd) > 1e-3, "the loss must depend on Δ_η"


def test_error_grows_smoothly_with_mixer_delay():
    """No steps between whole ticks: the RMSE over Δ_η 1.8-2.2 ms is monotone and its jumps
    between 0.05 ms neighbours are small against its change over the range."""
    cfg = SimConfig(duration=2.0)
    delays = np.linspace(0.0018, 0.0022, 9)
    veh = dcjax.crazyflie()
    vehicles = dcjax.stack([dcjax.crazyflie(mixer_delay=float(d)) for d in delays])
    ctrls = dcjax.stack([dcjax.diff_flat(veh)] * len(delays))
    paths = dcjax.stack([dcjax.figure_eight()] * len(delays))
    rmse = runner.run_batch(vehicles, ctrls, paths, cfg).rmse
    steps = np.diff(rmse)
    assert np.all(steps > 0)
    assert np.max(steps) < 0.4 * (rmse[-1] - rmse[0])


def test_a_batch_without_a_config_gets_buffers_for_its_largest_delay_and_a_given_one_is_checked():
    """0-30 ms of Δ_η exceeds the default 8-slot buffer (13 steps): left out, the config grows
    to fit and flies as the explicitly sized config does; given, it is refused in its units."""
    veh = dcjax.crazyflie()
    delays = [0.0, 0.012, 0.03]
    vehicles = dcjax.stack([dataclasses.replace(veh, mixer_delay=jnp.float32(d))
                            for d in delays])
    ctrls = dcjax.stack([dcjax.comb_dc(veh)] * 3)
    trajs = dcjax.stack([dcjax.figure_eight()] * 3)
    sized = dcjax.rollout_batch(vehicles, ctrls, trajs)
    given = dcjax.rollout_batch(vehicles, ctrls, trajs, SimConfig(mixer_delay_capacity=17))
    np.testing.assert_array_equal(sized.rmse, given.rmse)
    assert sized.rmse[2] > sized.rmse[0]
    with pytest.raises(dcjax.DcjaxError,
                       match=r"30 physics steps.*to at least 17 \(slots, one per mixer sample\)"):
        dcjax.rollout_batch(vehicles, ctrls, trajs, SimConfig())


def test_stacking_vehicles_of_different_loop_rates_is_one_clear_error():
    with pytest.raises(dcjax.DcjaxError, match=r"item 1 differs.*position_hz=50\.0.*separate "
                                               r"batches"):
        dcjax.stack([dcjax.crazyflie(), dcjax.intel_aero()])
    with pytest.raises(dcjax.DcjaxError, match="empty"):
        dcjax.stack([])


def test_the_exact_read_has_the_interpolating_reads_slope_in_the_delay():
    """`arrival_read`: the value of the exact read, the tangent of the interpolating read (the
    two taps around the delay), and a reverse mode that is the transpose of that tangent."""
    from dcjax.model.delay import arrival_read

    rng = np.random.default_rng(0)
    buffer = jnp.asarray(rng.normal(size=(8, 3)), F64)
    with jax.enable_x64(True):
        for delay in (2.0, 2.4, 3.7):
            d = jnp.asarray(delay, F64)
            value, slope = jax.jvp(lambda x: arrival_read(buffer, 11, x, 1), (d,),
                                   (jnp.ones_like(d),))
            np.testing.assert_array_equal(value, delay_line_read(buffer, 11, arrival_ticks(d)))
            whole, _ = split_delay(d)
            taps = [delay_line_read(buffer, 11, (whole + k, 0.0)) for k in (0, 1)]
            np.testing.assert_allclose(slope, taps[1] - taps[0], rtol=1e-12)
            weights = jnp.asarray([0.3, -1.2, 0.7], F64)
            reverse = jax.grad(lambda x: jnp.dot(weights, arrival_read(buffer, 11, x, 1)))(d)
            np.testing.assert_allclose(reverse, jnp.dot(weights, slope), rtol=1e-12)


def test_the_exact_rollouts_gradient_in_position_delay_is_the_interpolating_rollouts_from_above():
    """At a whole tick (10 ms = 5 attitude ticks) the exact and the interpolating rollouts are
    the same, so the exact rollout's jvp equals the interpolating rollout's derivative from
    above: its jvp just past the tick and its one-sided difference (2e-8 s: ~3e-5 off); between
    ticks it is not 0."""
    with jax.enable_x64(True):
        veh = jax.tree.map(lambda x: jnp.asarray(x, F64), dcjax.crazyflie())
        ctrl, path = dcjax.comb_dc(veh), dcjax.figure_eight()
        config = SimConfig(duration=1.0, dtype="float64")

        def jvp_of(read):
            def rmse(delay):
                return dcjax.rollout(dataclasses.replace(veh, position_delay=delay), ctrl, path,
                                     dataclasses.replace(config, delay_read=read)).rmse
            return jax.jit(lambda d: jax.jvp(rmse, (d,), (jnp.ones_like(d),)))

        exact, interp = jvp_of("exact"), jvp_of("interpolate")
        d0 = jnp.asarray(0.010, F64)
        (_, forward), (base, above) = exact(d0), interp(d0 + 1e-9)
        one_sided = (interp(d0 + 2e-8)[0] - interp(d0)[0]) / 2e-8
        inside = exact(jnp.asarray(0.0113, F64))[1]
    assert float(inside) != 0.0
    np.testing.assert_allclose(forward, above, rtol=1e-4)
    np.testing.assert_allclose(forward, one_sided, rtol=1e-3)
