"""Closed-loop behaviour: stability of all five controllers, batching, recompilation, dtypes."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import dcjax
from dcjax import (
    CONTROLLER_NAMES,
    SimConfig,
    circle,
    controller,
    crazyflie,
    figure_eight,
    hover,
    intel_aero,
    rollout,
    rollout_batch,
    stack,
)
from dcjax.sim import runner
from dcjax.sim.clock import capacities_for

VEHICLES = {"intel_aero": intel_aero, "crazyflie": crazyflie}
PATHS = {"circle": circle, "figure8": figure_eight}
# "Tracks stably": well inside the 1 m divergence bound and far below the path's size; the
# worst nominal case (Casc. PID on the Aero circle) measures ~15 cm RMSE.
TRACKING_RMSE_BOUND = 0.25   # m
# Hover from exactly on the reference: only round-off moves the vehicle.
HOVER_BOUND = 1e-4           # m
# A vmapped float64 batch against single rollouts: the same arithmetic, fused differently.
BATCH_RTOL_F64 = 1e-10
# float32 against float64 on the standard experiments: error metrics agree to
# 1e-3 relative + 0.1 mm absolute (measured: ~1e-5 relative).
F32_F64_RTOL, F32_F64_ATOL = 1e-3, 1e-4
SHORT = SimConfig(duration=4.0)


@pytest.mark.parametrize("vname", sorted(VEHICLES))
@pytest.mark.parametrize("cname", CONTROLLER_NAMES)
def test_every_controller_holds_hover(vname, cname):
    veh = VEHICLES[vname]()
    m = dcjax.simulate(veh, controller(cname, veh), hover(), SHORT)
    assert not bool(m.diverged)
    assert float(m.max_err) < HOVER_BOUND


@pytest.mark.parametrize("vname", sorted(VEHICLES))
@pytest.mark.parametrize("pname", sorted(PATHS))
def test_every_controller_tracks_both_paths_at_nominal_delays(vname, pname):
    veh = VEHICLES[vname]()
    ctrls = stack([controller(c, veh) for c in CONTROLLER_NAMES])
    n = len(CONTROLLER_NAMES)
    m = rollout_batch(stack([veh] * n), ctrls, stack([PATHS[pname]()] * n), SimConfig())
    assert not np.any(np.asarray(m.diverged)), m
    assert np.all(np.asarray(m.rmse) < TRACKING_RMSE_BOUND), m.rmse
    assert np.all(np.asarray(m.rmse) > 0), "a delayed vehicle cannot track perfectly"


def test_vmap_equals_loop_of_single_rollouts():
    """An identity check, so in float64 (float32 batched and single programs are fused
    differently by XLA and differ by ~1e-5 relative, processor-dependent)."""
    f64 = jnp.float64
    veh = crazyflie(dtype=f64)
    items = []
    for i, cname in enumerate(CONTROLLER_NAMES):
        v = crazyflie(position_delay=0.004 * (i + 1), mixer_delay=0.001 * i + 0.0003,
                      motor_gain=15.0 + 5 * i, dtype=f64)
        traj = (circle(radius=0.5 + 0.2 * i, dtype=f64) if i % 2
                else figure_eight(height=0.1 * i + 0.1, dtype=f64))
        items.append((v, controller(cname, veh, dtype=f64), traj))
    cfg = SimConfig(duration=4.0, dtype="float64")
    batch = rollout_batch(*[stack(list(col)) for col in zip(*items)], config=cfg)
    single = jax.jit(rollout, static_argnames="config")
    for k, (v, c, t) in enumerate(items):
        m = single(v, c, t, config=cfg)
        np.testing.assert_allclose(batch.rmse[k], m.rmse, rtol=BATCH_RTOL_F64)
        np.testing.assert_allclose(batch.max_err[k], m.max_err, rtol=BATCH_RTOL_F64)


def test_new_delays_and_gains_do_not_recompile():
    veh = intel_aero()
    n = 4
    cfg = SimConfig(duration=1.0)
    base = (stack([veh] * n), stack([controller("comb_dc", veh)] * n), stack([circle()] * n))
    program, _ = runner.rollout_program(cfg, False, runner.devices_of())
    program.clear_cache()
    rollout_batch(*base, config=cfg)
    assert program._cache_size() == 1
    vehicles = stack([intel_aero(position_delay=0.005 * (i + 1), mixer_delay=0.001 * i,
                                 motor_gain=30.0 + i) for i in range(n)])
    ctrls = stack([controller("comb_dc", veh, gains=dcjax.GainSet(kp=1.5 + i)) for i in range(n)])
    trajs = stack([circle(radius=0.5 + i * 0.1, period=3.0) for i in range(n)])
    m = rollout_batch(vehicles, ctrls, trajs, config=cfg)
    assert program._cache_size() == 1, "changing array leaves must not recompile"
    assert len(set(np.asarray(m.rmse).round(9).tolist())) == n, "the new values must take effect"


def test_programs_ask_for_the_faster_cpu_codegen_and_fly_the_same_rollouts():
    """Every program asks for XLA's older fusion code generator and no YNNPACK library fusions
    (both faster, docs/benchmarks.md). The programs must fly the rollouts XLA's defaults fly,
    and the YNNPACK option must really reach the compiler: at 256 rollouts per device XLA's
    defaults hand small dots to YNNPACK (they show in the optimised HLO), ours none."""
    veh = crazyflie()
    devices = runner.devices_of()
    if runner.compiler_options(devices) != {**runner.EMITTERS_OFF, **runner.YNN_OFF}:
        pytest.skip("this jaxlib's compiler lacks the fusion-emitter or YNNPACK option")
    n = 256 * len(devices)
    args = jax.tree.map(lambda x: jnp.broadcast_to(x, (n,) + x.shape),
                        (veh, controller("comb_dc", veh), figure_eight()))
    cfg = SimConfig(duration=0.2)
    program, shard = runner.rollout_program(cfg, False, devices)
    defaults = jax.jit(jax.vmap(functools.partial(rollout, config=cfg)), in_shardings=shard,
                       out_shardings=shard)
    args = jax.device_put(args, shard)
    ours, theirs = (p.lower(*args).compile().as_text() for p in (program, defaults))
    assert "__ynn_fusion" not in ours
    np.testing.assert_allclose(np.asarray(program(*args).rmse),
                               np.asarray(defaults(*args).rmse), rtol=1e-5)
    if "__ynn_fusion" not in theirs:     # XLA's CPU heuristics differ by processor
        pytest.skip("on this processor XLA's defaults hand no fusion to YNNPACK either")


def test_float32_rollout_stays_float32_with_x64_enabled():
    assert jax.config.jax_enable_x64
    veh = crazyflie()
    m, trace = dcjax.simulate_trace(veh, controller("comb_dc", veh), figure_eight(),
                                    SimConfig(duration=1.0))
    for leaf in jax.tree.leaves((m.rmse, m.max_err, trace.pos, trace.quat, trace.eta)):
        assert leaf.dtype == jnp.float32


@pytest.mark.parametrize("vname", sorted(VEHICLES))
@pytest.mark.parametrize("pname", sorted(PATHS))
def test_float32_matches_float64_on_standard_experiments(vname, pname):
    veh = VEHICLES[vname]()
    n = len(CONTROLLER_NAMES)
    args = (stack([veh] * n), stack([controller(c, veh) for c in CONTROLLER_NAMES]),
            stack([PATHS[pname]()] * n))
    m32 = rollout_batch(*args, config=SimConfig(dtype="float32"))
    m64 = rollout_batch(*args, config=SimConfig(dtype="float64"))
    assert m64.rmse.dtype == jnp.float64
    np.testing.assert_allclose(m32.rmse, m64.rmse, rtol=F32_F64_RTOL, atol=F32_F64_ATOL)
    np.testing.assert_allclose(m32.max_err, m64.max_err, rtol=F32_F64_RTOL, atol=F32_F64_ATOL)


def test_trace_is_consistent_with_metrics():
    veh = intel_aero()
    m, tr = dcjax.simulate_trace(veh, controller("pos_dc", veh), circle(), SimConfig(duration=2.0))
    err = np.linalg.norm(np.asarray(tr.pos) - np.asarray(tr.pos_d), axis=1)
    assert tr.pos.shape == (2000, 3)
    np.testing.assert_allclose(np.sqrt(np.mean(err**2)), m.rmse, rtol=1e-5)
    np.testing.assert_allclose(np.max(err), m.max_err, rtol=1e-5)
    np.testing.assert_allclose(tr.t[-1], 2.0, rtol=1e-6)


def test_longer_delays_hurt_uncompensated_control():
    base = crazyflie()
    ctrl = controller("diff_flat", base)
    slow = crazyflie(position_delay=0.03, mixer_delay=0.006, motor_gain=10.0)
    m_nom = dcjax.simulate(base, ctrl, figure_eight())
    m_slow = dcjax.simulate(slow, ctrl, figure_eight())
    assert float(m_slow.rmse) > 1.5 * float(m_nom.rmse)


def test_divergence_is_flagged_with_time():
    veh = crazyflie(position_delay=0.09, mixer_delay=0.02, motor_gain=4.0)
    cfg = capacities_for(veh, SimConfig(), 0.09, 0.02)
    m = dcjax.simulate(veh, controller("casc_pid", veh), circle(), cfg)
    assert bool(m.diverged)
    assert 0.0 < float(m.diverged_at) <= 10.0
