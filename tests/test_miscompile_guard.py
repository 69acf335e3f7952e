"""A guard against the miscompile class of jax-ml/jax#39103 (jaxlib 0.10.2 on CPU: a vmapped
small matrix-vector product followed by a reduction returns wrong values under jit from 16 385
rows in float64). The shapes dcjax runs at that size: a batch of 40 000 rollouts per device, and
identification's residual sums over 40 000 windows. Each must equal the same computation done
in pieces of 4 000, which stay far below the threshold."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from dcjax.commands.identify import parse_identify
from dcjax.model.controllers import controller
from dcjax.model.trajectory import figure_eight
from dcjax.model.vehicle import crazyflie
from dcjax.sim import runner
from dcjax.sim.clock import SimConfig
from dcjax.sysid import shooting
from dcjax.sysid.synthetic import synthetic_log

ROWS = 40_000
PIECE = 4_000
# The same float64 arithmetic row by row; a program of another batch size may vectorise a row
# differently (seen: 1 of 80 000 RMSEs 1.6e-16 m apart). The miscompile returns wrong rows.
RTOL, ATOL_M = 1e-9, 1e-12


def test_a_batch_of_40000_rollouts_per_device_equals_it_in_pieces():
    devices = runner.devices_of()
    n = ROWS * len(devices)
    veh, path = crazyflie(jnp.float64), figure_eight(dtype=jnp.float64)
    ctrl = controller("comb_dc", veh)
    delays = np.linspace(0.0, 0.008, n)
    vehicles = dataclasses.replace(
        jax.tree.map(lambda x: np.broadcast_to(np.asarray(x), (n,) + np.shape(x)), veh),
        mixer_delay=delays)
    ctrls = jax.tree.map(lambda x: np.broadcast_to(np.asarray(x), (n,) + np.shape(x)), ctrl)
    paths = jax.tree.map(lambda x: np.broadcast_to(np.asarray(x), (n,) + np.shape(x)), path)
    config = SimConfig(duration=0.02, dtype="float64")
    whole = runner.run_batch(vehicles, ctrls, paths, config)
    pieces = runner.run_batch(vehicles, ctrls, paths, config, chunk_size=PIECE)
    assert np.all(np.isfinite(whole.rmse)) and np.ptp(whole.rmse) > 0
    np.testing.assert_allclose(whole.rmse, pieces.rmse, rtol=RTOL, atol=ATOL_M)
    np.testing.assert_allclose(whole.max_err, pieces.max_err, rtol=RTOL, atol=ATOL_M)


def test_identification_residuals_over_40000_windows_equal_their_sum_in_pieces():
    spec = parse_identify({"name": "guard", "logs": {"train": ["synthetic"]},
                           "model": {"window": 0.05, "stride": 0.05}})
    vehicle = crazyflie(jnp.float64, mixer_delay=0.01, motor_gain=20.0)
    log = synthetic_log(vehicle, thrust_scale=0.7, seed=0, duration=4.0)
    win = shooting.cut_windows(log, spec.windows, spec.motor_order)
    repeats = -(-ROWS // win.start.shape[0])
    per_window = ("start", "offset", "time", "omega0", "quat0", "vel_b0", "acc_xy0",
                  "omega_hist", "gyro", "acc_z", "mask")

    def windows(rows):
        return dataclasses.replace(win, **{k: np.concatenate([getattr(win, k)] * repeats)[rows]
                                           for k in per_window})

    sums = jax.jit(shooting.residual_sums, static_argnums=(2, 4, 5))
    steps = shooting.window_steps(win)
    beta = jnp.zeros(3, jnp.float64)          # one bias for every piece, so the sums add up
    whole, count, _ = sums(vehicle, 0.7, spec.cmap, jax.tree.map(jnp.asarray, windows(
        slice(0, ROWS))), spec.windows, steps, 0.0, beta)
    parts = [sums(vehicle, 0.7, spec.cmap, jax.tree.map(jnp.asarray, windows(
        slice(k, k + PIECE))), spec.windows, steps, 0.0, beta) for k in range(0, ROWS, PIECE)]
    assert int(count) == sum(int(c) for _, c, _ in parts) > ROWS
    np.testing.assert_allclose(np.asarray(whole), np.sum([np.asarray(s) for s, _, _ in parts],
                                                          axis=0), rtol=RTOL)
