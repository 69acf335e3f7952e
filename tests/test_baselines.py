"""The benchmark baselines fly the same closed loop as dcjax (so the speed-ups are honest)."""

import numpy as np

import dcjax
from dcjax.baseline_numpy import run_numpy_batch, run_python_loop
from dcjax import SimConfig, rollout_batch, stack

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
