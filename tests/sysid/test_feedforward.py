"""The setpoint's feed-forward for a replay's what-if: derivatives of unevenly logged samples
against the analytic ones, and none across a jump."""

import numpy as np

from dcjax.sysid.replaylog import FEEDFORWARD_WINDOW_S, setpoint_feedforward


def _circle(t, radius=0.5, period=4.0):
    w = 2.0 * np.pi / period
    pos = np.stack([radius * np.cos(w * t), radius * np.sin(w * t), np.ones_like(t)], -1)
    vel = np.stack([-radius * w * np.sin(w * t), radius * w * np.cos(w * t), 0 * t], -1)
    acc = np.stack([-radius * w * w * np.cos(w * t), -radius * w * w * np.sin(w * t), 0 * t], -1)
    return pos, vel, acc


def test_the_feedforward_of_an_unevenly_logged_circle_is_its_velocity_and_acceleration():
    """Samples 10 ms apart ± 3 ms, positions rounded to 0.1 mm as a log writes them: the
    velocity within 1 % of |v| and the acceleration within 5 % of |a| away from the ends (a
    plain difference of the same samples is off by more than 20 %)."""
    rng = np.random.default_rng(0)
    t = np.cumsum(0.01 + rng.uniform(-0.003, 0.003, 800))
    pos, vel, acc = _circle(t)
    logged = np.round(pos, 4)
    ff = setpoint_feedforward(t, logged)
    inner = (t > t[0] + FEEDFORWARD_WINDOW_S) & (t < t[-1] - FEEDFORWARD_WINDOW_S)
    speed, accel = np.linalg.norm(vel[0]), np.linalg.norm(acc[0])
    assert np.max(np.linalg.norm(ff[inner, :3] - vel[inner], axis=1)) < 0.01 * speed
    assert np.max(np.linalg.norm(ff[inner, 3:] - acc[inner], axis=1)) < 0.05 * accel
    plain = np.gradient(np.gradient(logged, t, axis=0), t, axis=0)
    assert np.max(np.linalg.norm(plain[inner] - acc[inner], axis=1)) > 0.2 * accel


def test_a_setpoint_jump_sends_no_feedforward_around_it():
    """A 0.5 m step at 3 s: zero velocity and acceleration within the window of it, the
    circle's elsewhere."""
    t = np.arange(600) * 0.01
    pos, vel, _ = _circle(t)
    pos[300:, 0] += 0.5
    ff = setpoint_feedforward(t, pos)
    near = np.abs(t - 3.0) <= FEEDFORWARD_WINDOW_S
    assert np.all(ff[near] == 0.0)
    away = (np.abs(t - 3.0) > 2 * FEEDFORWARD_WINDOW_S) & (t > 0.3) & (t < 5.7)
    assert np.max(np.linalg.norm(ff[away, :3] - vel[away], axis=1)) < 0.01
