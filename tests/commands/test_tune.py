"""Autotuning: gradients against finite differences, parameterisation, and optimality."""

import functools
import os

import jax.numpy as jnp
import numpy as np
import pytest

from dcjax.commands.tune import (
    apply_params,
    compile_loss,
    decode,
    encode,
    load_tune,
    make_loss,
    parse_tune,
    tune,
    tune_programs,
    value_and_grad,
)
from dcjax.errors import DcjaxError
from dcjax.model.controllers import controller
from dcjax.model.vehicle import PRESETS

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
# float64 central differences with step 1e-4 in θ on a smooth loss: truncation ~1e-8 relative.
GRAD_RTOL = 1e-4
FD_STEP = 1e-4
# Two splits of one lead time in float64: the only difference is the round-off of 1/(1/τ) vs
# τ, ~1e-16 relative, which the 2 s closed loop amplifies far less than 1e-9. (In float32 the
# same check differs by up to 4e-5 between processors: XLA's CPU code generation differs.)
SPLIT_RTOL = 1e-9


def _small_raw(**over) -> dict:
    raw = {"vehicle": "crazyflie", "controller": "comb_dc", "duration": 1.0, "dtype": "float64",
           "train": {"trajectories": [{"family": "figure8", "width": 0.6, "height": 0.2,
                                       "period": 3.0},
                                      {"family": "circle", "radius": 0.5, "period": 3.0}]},
           "test": {"trajectories": [{"family": "circle", "radius": 0.4, "period": 3.0}]},
           "optimizer": {"iterations": 12, "learning_rate": 0.1}}
    raw.update(over)
    return raw


def _small(**over):
    return parse_tune(_small_raw(**over))


@functools.lru_cache(maxsize=None)
def _gradient_programs(gradient):
    """The loss and its gradient, compiled once per mode for every test point."""
    spec = _small(gradient=gradient, free=["lead_f_xy", "lead_f_z", "lead_eta", "kp_scale"])
    ctrl = controller("comb_dc", PRESETS["crazyflie"](dtype=jnp.float64), dtype=jnp.float64)
    loss, data = make_loss(spec, ctrl, spec.train)
    return compile_loss(value_and_grad(loss, gradient), data), compile_loss(loss, data)


@pytest.mark.parametrize("gradient", ["forward", "reverse"])
@pytest.mark.parametrize("point", [0, 1, 2])
def test_gradient_matches_central_finite_differences(gradient, point):
    step, f = _gradient_programs(gradient)
    theta = jnp.asarray([[-0.8, -1.2, -0.5, 0.1], [0.3, -0.4, -1.0, -0.2],
                         [-0.2, 0.5, 0.2, 0.3]][point], jnp.float64)
    value, grad = step(theta)
    for k in range(theta.shape[0]):
        e = jnp.zeros_like(theta).at[k].set(FD_STEP)
        fd = (float(f(theta + e)) - float(f(theta - e))) / (2 * FD_STEP)
        assert float(grad[k]) == pytest.approx(fd, rel=GRAD_RTOL, abs=1e-9), (k, grad, fd)
    assert float(value) == pytest.approx(float(f(theta)), rel=1e-12)


def test_decode_stays_in_bounds_and_inverts_encode():
    spec = _small(bounds={"lead_f_xy": {"low": 0.005, "high": 0.2}})
    for theta in (jnp.full(3, -50.0), jnp.full(3, 50.0), jnp.zeros(3)):
        vals = decode(theta, spec)
        for p, v in vals.items():
            lo, hi = spec.bounds[p]
            assert lo * (1 - 1e-6) <= float(v) <= hi * (1 + 1e-6)
    target = {"lead_f_xy": 0.03, "lead_f_z": 0.02, "lead_eta": 0.06}
    back = decode(encode(target, spec), spec)
    for p in target:
        assert float(back[p]) == pytest.approx(target[p], rel=1e-6)


def test_only_lead_times_matter():
    """(5.14)/(5.17) see Λ, Δ only through Λ⁻¹ + Δ: two splits of one lead fly identically."""
    veh = PRESETS["crazyflie"](dtype=jnp.float64)
    a = controller("comb_dc", veh, dtype=jnp.float64)
    b = apply_params(a, {"lead_f_xy": 0.0 + float(1 / a.comp_lambda_f[0] + a.comp_delta_f),
                         "lead_f_z": float(1 / a.comp_lambda_f[1] + a.comp_delta_f),
                         "lead_eta": float(1 / a.comp_lambda_eta + a.comp_delta_eta)})
    assert float(b.comp_delta_f) == 0.0 and float(a.comp_delta_f) > 0
    from dcjax import figure_eight, simulate
    from dcjax.sim.clock import SimConfig

    cfg = SimConfig(duration=2.0, dtype="float64")
    path = figure_eight(dtype=jnp.float64)
    ra, rb = simulate(veh, a, path, cfg).rmse, simulate(veh, b, path, cfg).rmse
    assert float(ra) == pytest.approx(float(rb), rel=SPLIT_RTOL)


LEAD_ETA_TUNE = dict(free=["lead_eta"], bounds={"lead_eta": {"low": 0.002, "high": 0.3}},
                     dtype="float32", optimizer={"iterations": 15, "learning_rate": 0.2})


@pytest.fixture(scope="module")
def lead_eta_tune(tmp_path_factory):
    """One free lead time (float32), tuned from a bad start with its state file: one compiled
    set of tune programs for the tests below (tune_programs caches them per spec)."""
    spec = _small(**LEAD_ETA_TUNE)
    state = str(tmp_path_factory.mktemp("tune") / "full.json")
    return spec, tune(spec, progress=False, state_path=state)


def test_the_python_function_tunes_as_the_command_and_writes_only_when_asked(
        lead_eta_tune, tmp_path, monkeypatch):
    """`dcjax.tune(dict)`: the same iterates as the command's tune of the same config, nothing
    written until `.write`, which writes the command's files."""
    import dcjax

    monkeypatch.chdir(tmp_path)
    result = dcjax.tune(_small_raw(**LEAD_ETA_TUNE))
    assert list(tmp_path.iterdir()) == []
    _, full = lead_eta_tune
    assert result.final_lead_times == full["final_lead_times"]
    assert [h.loss_rmse_m for h in result.history] == [h["loss_rmse_m"] for h in full["history"]]
    result.write(str(tmp_path / "out"))
    assert {f.name for f in (tmp_path / "out").iterdir()} >= {"tune.json", "convergence.png"}


def test_tuning_reduces_loss_from_a_bad_start_and_matches_grid_optimum(lead_eta_tune):
    """The tuned loss is within 2% of the best point of a dense grid (16 geometric points over
    the bounds, then 12 inside the bracket around the best of them: ratio 1.016 between
    neighbours there, denser than 60 points over the bounds)."""
    spec, result = lead_eta_tune
    assert result["final_rmse_m"]["train"] <= result["initial_rmse_m"]["train"]
    _, loss, _, _ = tune_programs(spec)       # the tune's own compiled training loss
    at = lambda g: float(loss(encode({"lead_eta": float(g)}, spec)))  # noqa: E731
    coarse = np.geomspace(0.002, 0.3, 16)
    values = [at(g) for g in coarse]
    i = int(np.argmin(values))
    fine = np.geomspace(coarse[max(i - 1, 0)], coarse[min(i + 1, 15)], 14)[1:-1]
    best = min(values + [at(g) for g in fine])
    assert result["final_rmse_m"]["train"] <= 1.02 * best, (result["final_rmse_m"], best)
    assert set(result) >= {"initial_params", "final_params", "initial_lead_times",
                           "final_lead_times", "initial_rmse_m", "final_rmse_m", "history",
                           "wall_s"}
    assert len(result["history"]) == 15


def test_interrupted_tune_resumes_to_the_same_result(lead_eta_tune, tmp_path):
    """Stopped after 2 of 15 iterations, refused without --resume, then resumed: the same
    iterates as the uninterrupted run (bit-identical history and lead times)."""
    spec, full = lead_eta_tune
    state = str(tmp_path / "b.json")
    assert tune(spec, progress=False, state_path=state, stop_after=2) is None
    with pytest.raises(DcjaxError, match="--resume"):
        tune(spec, progress=False, state_path=state)
    resumed = tune(spec, progress=False, state_path=state, resume=True)
    assert [h["loss_rmse_m"] for h in resumed["history"]] == \
        [h["loss_rmse_m"] for h in full["history"]]
    assert resumed["final_lead_times"] == full["final_lead_times"]


def test_ready_tune_configs_parse():
    for name in ("tune_crazyflie", "tune_aero", "tune_high_delay"):
        spec = load_tune(os.path.join(REPO, "configs", f"{name}.toml"))
        assert spec.free == ("lead_f_xy", "lead_f_z", "lead_eta")
        assert len(spec.train) == 8 and len(spec.test) == 4
    high = load_tune(os.path.join(REPO, "configs", "tune_high_delay.toml"))
    assert float(high.plants[0].position_delay) == pytest.approx(0.03)
    assert float(high.plants[0].motor_gain) == pytest.approx(20.0 / 3)
