"""The benchmark baselines fly the same closed loop as dcjax (so the speed-ups are honest)."""

import numpy as np
import pytest

import dcjax
from dcjax import SimConfig, rollout_batch, stack
from dcjax.sim.baseline_numpy import run_numpy_batch, run_python_loop

# Both are float64 implementations of the same equations in the same order; they differ only
# in summation order, so RMSE agrees to far better than the required 1e-5 relative.
BASELINE_RTOL = 1e-5


def _batch():
    veh = [dcjax.intel_aero(), dcjax.intel_aero(position_delay=0.013, mixer_delay=0.0035,
                                                motor_gain=40.0), dcjax.intel_aero()]
    trajs = [dcjax.circle(), dcjax.figure_eight(), dcjax.circle(radius=0.5, period=2.0)]
    ctrls = [dcjax.casc_pid(v) for v in veh]
    return stack(veh), stack(ctrls), stack(trajs)


def test_numpy_and_python_loop_baselines_match_dcjax_in_float64():
    cfg = SimConfig(duration=0.6, dtype="float64")
    args = _batch()
    m = rollout_batch(*args, config=cfg)
    rmse_np, max_np = run_numpy_batch(*args, cfg)
    np.testing.assert_allclose(rmse_np, np.asarray(m.rmse), rtol=BASELINE_RTOL)
    np.testing.assert_allclose(max_np, np.asarray(m.max_err), rtol=BASELINE_RTOL)
    rmse_loop, _ = run_python_loop(*args, cfg)
    np.testing.assert_allclose(rmse_loop, np.asarray(m.rmse), rtol=BASELINE_RTOL)
    assert np.all(np.asarray(m.rmse) > 1e-3), "the rollouts must track with visible error"


def _numba_baseline():
    pytest.importorskip("numba", reason="numba is the optional [bench] extra "
                        "(pip install -e '.[bench]'); the compiled baseline needs it")
    from dcjax.sim import baseline_numba

    return baseline_numba


def _all_controllers(dtype):
    """Every controller on both presets, the plant delays off whole ticks (so the exact and
    interpolated reads differ), circles and figure-∞s mixed."""
    veh = [dcjax.intel_aero(dtype=dtype), dcjax.crazyflie(dtype=dtype),
           dcjax.intel_aero(position_delay=0.013, mixer_delay=0.0035, motor_gain=40.0,
                            dtype=dtype),
           dcjax.crazyflie(position_delay=0.0071, mixer_delay=0.0117, dtype=dtype)]
    paths = [dcjax.circle(dtype=dtype), dcjax.figure_eight(dtype=dtype)]
    groups = {}
    for i, v in enumerate(veh):
        items = [(v, dcjax.controller(c, v, dtype=dtype), paths[(i + k) % 2])
                 for k, c in enumerate(dcjax.CONTROLLER_NAMES)]
        groups.setdefault(v.name, []).extend(items)
    return [tuple(stack(list(col)) for col in zip(*items)) for items in groups.values()]


def test_numba_baseline_matches_dcjax_in_float64():
    """Both presets in the exact semantics; the interpolated reads on the Crazyflie (whose
    delays here are off whole ticks on both lines)."""
    nb = _numba_baseline()
    intel, crazyflie = _all_controllers(np.float64)   # one batch per preset (its loop rates)
    for delay_read, args in (("exact", intel), ("exact", crazyflie),
                             ("interpolate", crazyflie)):
        cfg = SimConfig(duration=0.6, dtype="float64", delay_read=delay_read)
        m = rollout_batch(*args, config=cfg)
        rmse, max_err, diverged_at = nb.rollout_batch(*args, cfg)
        np.testing.assert_allclose(rmse, np.asarray(m.rmse), rtol=BASELINE_RTOL)
        np.testing.assert_allclose(max_err, np.asarray(m.max_err), rtol=BASELINE_RTOL)
        np.testing.assert_array_equal(diverged_at, np.asarray(m.diverged_at))
        assert np.all(np.asarray(m.rmse) > 1e-4), "the rollouts must track with visible error"


def test_numba_float32_program_computes_in_float32():
    """Every value in every function of the float32 program is float32 (no silent promotion of
    a literal or an int), and it flies to float32 round-off of dcjax's float32 rollouts."""
    nb = _numba_baseline()
    cfg = SimConfig(duration=0.6)
    args = _all_controllers(np.float32)[1]
    rmse, _, _ = nb.rollout_batch(*args, cfg)
    assert rmse.dtype == np.float32
    np.testing.assert_allclose(rmse, np.asarray(rollout_batch(*args, config=cfg).rmse),
                               rtol=1e-3)
    simulate, helpers = nb.program("float32")
    for fn in (simulate, *helpers):
        for overload in fn.overloads.values():
            wide = {k: str(t) for k, t in overload.fndesc.typemap.items() if "float64" in str(t)}
            assert not wide, f"{fn.__name__} computes in float64: {wide}"


def test_baselines_refuse_the_flapping_moment_they_do_not_model():
    """The baselines are the chapter's plant: asked to fly SimConfig.flapping they say so."""
    cfg = SimConfig(duration=0.6, dtype="float64", flapping=True)
    with pytest.raises(ValueError, match="flapping"):
        run_numpy_batch(*_batch(), cfg)
    with pytest.raises(ValueError, match="flapping"):
        run_python_loop(*_batch(), cfg)
    nb = _numba_baseline()
    with pytest.raises(ValueError, match="flapping"):
        nb.rollout_batch(*_batch(), cfg)


def test_stage_costs_times_every_stage_at_its_rate_in_the_loop(tmp_path):
    """`benchmarks/stage_costs.py` (the stage table of docs/benchmarks.md) times every stage, and weighs each by
    how often the Crazyflie loop calls it per physics step (Table 5.1 rates: 1 kHz physics,
    500 Hz attitude and mixer, 100 Hz position)."""
    import json

    from benchmarks import stage_costs

    out = tmp_path / "stages.json"
    assert stage_costs.main(["--batch", "4", "--calls", "3", "--repeats", "1",
                             "--out", str(out)]) == 0
    stages = {r["stage"]: r for r in json.loads(out.read_text())["stages"]}
    expected = {"physics step (RK4, the motors' lag inside it)": 1.0,
                "tracking error (p_d(t) and the squared error)": 1.0,
                "attitude loop": 0.5, "rate loop + mixer": 0.5,
                "position loop (with the flatness map)": 0.1,
                "of it: the flatness map with the reference": None,
                "force line: push": 0.1, "force line: read": 0.5, "motor line: read": 1.0}
    assert {k: v["calls_per_physics_step"] for k, v in stages.items()} == pytest.approx(expected)
    assert all(np.isfinite(r["ns_per_call_best"]) and r["ns_per_call_best"] > 0
               for r in stages.values())


def test_bench_reports_each_gradient_against_the_forward_rate_of_its_own_run():
    """`bench.json`'s gradient_over_forward pairs each forward-mode gradient with the forward
    program of the same controller, dtype and batch (the 1/8 target is read from it), and
    leaves out gradients that have no such forward run and reverse-mode ones."""
    from dcjax.commands.bench import gradient_over_forward

    def rec(mode, batch, rate, dtype="float32", ctrl="comb_dc"):
        return {"mode": mode, "batch": batch, "rollout_steps_per_s": rate, "dtype": dtype,
                "controller": ctrl}

    records = [rec("forward", 256, 1.2e7), rec("forward", 4096, 1.6e7),
               rec("forward", 4096, 9e6, ctrl="casc_pid"), rec("forward", 4096, 8e6, "float64"),
               rec("grad_fwd", 256, 1.5e6), rec("grad_fwd", 4096, 2e6),
               rec("grad_fwd", 1024, 2e6), rec("grad_rev", 256, 1e6)]
    assert gradient_over_forward(records) == pytest.approx(
        {"grad_fwd_comb_dc_float32_batch256": 1.5e6 / 1.2e7,
         "grad_fwd_comb_dc_float32_batch4096": 2e6 / 1.6e7})
