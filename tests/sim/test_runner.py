"""The batch runner: any batch size on 1 and 2 devices equals single rollouts; padded rows never
reach a loss or a summary."""

import dataclasses
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import dcjax
from dcjax import SimConfig
from dcjax.commands.tune import compile_loss, make_loss, parse_tune
from dcjax.model.controllers import controller, known_compensation
from dcjax.sim import runner

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
# A batch padded for the devices runs the same float32 program per row as a single rollout,
# but XLA fuses a batched program differently: measured up to 1.7e-5 relative (0.2 s rollouts,
# 1 mm RMSE), as in test_sweep.SWEEP_RTOL.
BATCH_RTOL = 1e-4
# ... and an absolute floor for the tiniest errors: 1e-7 m, measured 2.7e-8 m at 0.2 mm RMSE.
BATCH_ATOL = 1e-7
SHORT = 0.2       # s: rollouts in the runner and fuzz tests (10 position ticks of the Aero)



def _random_batch(n, seed):
    rng = np.random.default_rng(seed)
    items = []
    for _ in range(n):
        veh = dcjax.intel_aero(position_delay=float(rng.uniform(0, 0.03)),
                               mixer_delay=float(rng.uniform(0, 0.005)),
                               motor_gain=float(rng.uniform(20, 60)))
        c = dcjax.CONTROLLER_NAMES[rng.integers(5)]
        path = dcjax.circle(radius=float(rng.uniform(0.3, 1.0)))
        items.append((veh, known_compensation(controller(c, veh), veh), path))
    return items


def test_any_batch_size_on_any_device_count_equals_single_rollouts():
    """Batches of 1-9 rollouts on 1 and 2 devices, whole or in chunks, padded by the runner to
    one shape per device count (so this compiles two batch programs)."""
    cfg = dcjax.sim.clock.capacities_for(dcjax.intel_aero(), SimConfig(duration=SHORT), 0.03, 0.005)
    items = _random_batch(9, seed=1)
    single = jax.jit(dcjax.rollout, static_argnames="config")
    expected = np.array([float(single(*it, config=cfg).rmse) for it in items])
    for n_devices, size in ((1, 3), (2, 4)):
        devices = jax.local_devices()[:n_devices]
        for n in range(1, 10):
            args = [dcjax.stack(list(col)) for col in zip(*items[:n])]
            got = runner.run_batch(*args, cfg, devices=devices, chunk_size=size, pad_to=size)
            np.testing.assert_allclose(got.rmse, expected[:n], rtol=BATCH_RTOL, atol=BATCH_ATOL)
    whole = runner.run_batch(*[dcjax.stack(list(col)) for col in zip(*items[:3])], cfg)
    np.testing.assert_allclose(whole.rmse, expected[:3], rtol=BATCH_RTOL, atol=BATCH_ATOL)   # padded 3 → 4


def test_tune_loss_on_an_odd_batch_over_two_devices_is_the_mean_of_the_real_rows():
    """3 training rollouts on 2 devices: the padded row has weight 0 and the loss is the mean
    over the 3 real rollouts (each measured with the same program, one-hot weights)."""
    spec = parse_tune({"vehicle": "crazyflie", "controller": "mixer_dc", "duration": 0.5,
                       "train": {"trajectories": ["circle", "figure8"], "size_scale": [0.5, 0.8]},
                       "test": {"trajectories": ["circle"]}, "optimizer": {"iterations": 1}})
    spec = dataclasses.replace(spec, train=spec.train[:3])
    ctrl = controller(spec.controller, spec.base)
    loss, (vehicles, trajs, weights) = make_loss(spec, ctrl, spec.train)
    assert len(weights) == 4 and weights[3] == 0
    program = compile_loss(loss, (vehicles, trajs, weights))
    theta = jnp.zeros(1, jnp.float32)
    per_row = [float(compile_loss(loss, (vehicles, trajs, np.eye(4, dtype=np.float32)[k]))(theta))
               for k in range(4)]
    assert float(program(theta)) == pytest.approx(np.mean(per_row[:3]), rel=1e-6)
    assert per_row[3] == per_row[2], "the padding repeats the last real row"


def test_one_summary_counts_diverged_and_keeps_them_out():
    m = dcjax.Metrics(rmse=np.array([0.01, 0.03, np.nan, 2.0]), max_err=np.zeros(4),
                      diverged=np.array([False, False, True, True]), diverged_at=np.zeros(4))
    s = dcjax.batch_summary(m)
    assert s["rollouts"] == 4 and s["diverged"] == 2
    assert s["mean_rmse_m"] == pytest.approx(0.02) and s["max_rmse_m"] == pytest.approx(0.03)
    assert "excluded_from_stats" not in s
    assert dataclasses.fields(dcjax.Metrics)[2].name == "diverged"



def test_a_jaxlib_without_the_faster_codegen_options_compiles_with_its_defaults(monkeypatch):
    """As a newer jaxlib that removed the fusion-emitter switch: no option is passed, programs
    still compile and fly, and bench's check names what is missing."""
    import dcjax
    from dcjax.sim import runner as module

    monkeypatch.setattr(module, "_accepts", lambda options: False)
    devices = module.devices_of()
    assert module.compiler_options(devices) is None
    assert module.missing_compiler_options(devices) == [*module.EMITTERS_OFF, *module.YNN_OFF]
    program = module.jit(lambda x: x * 2.0)
    assert float(program(1.5)) == 3.0
    veh = dcjax.crazyflie()
    m = module.run_batch(dcjax.stack([veh]), dcjax.stack([dcjax.comb_dc(veh)]),
                         dcjax.stack([dcjax.hover()]), dcjax.SimConfig(duration=0.02),
                         pad_to=3)
    assert np.isfinite(m.rmse).all()
