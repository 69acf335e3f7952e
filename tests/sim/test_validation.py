"""Bad input gets a clear DcjaxError naming the parameter; nothing is silently wrong.

`BAD_INPUTS` is also the source of the table in docs/errors.md (`python tests/sim/test_validation.py`).
"""

import dataclasses
import math
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import dcjax
from dcjax import DcjaxError, SimConfig
from dcjax.commands.sweep import parse_sweep
from dcjax.commands.tune import parse_tune

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
CF = dict(mass=0.033, inertia=(1.57e-5, 1.66e-5, 2.93e-5), arm=0.046, kappa=0.006,
          thrust_to_weight=1.41, motor_gain=20.0, mixer_delay=0.002, position_delay=0.01)


def _vehicle(**over):
    return dcjax.make_vehicle(**{**CF, **over})


def _replace_ctrl(**over):
    veh = dcjax.crazyflie()
    ctrl = dataclasses.replace(dcjax.comb_dc(veh), **{k: jnp.asarray(v, jnp.float32)
                                                      for k, v in over.items()})
    return dcjax.simulate(veh, ctrl, dcjax.circle(), SimConfig(duration=0.2))


def _sweep(**over):
    raw = {"vehicles": ["crazyflie"], "controllers": ["comb_dc"], "grid": {"delay_scale": [1.0]}}
    raw.update(over)
    return parse_sweep(raw)


# (what is wrong, the call, a fragment the message must contain)
BAD_INPUTS = [
    ("non-positive mass", lambda: _vehicle(mass=0.0), "mass must be > 0"),
    ("negative inertia", lambda: _vehicle(inertia=(1e-5, -1e-5, 2e-5)), "positive definite"),
    ("non-diagonal inertia", lambda: _vehicle(inertia=[[1e-5, 1e-6, 0], [1e-6, 1e-5, 0],
                                                       [0, 0, 2e-5]]), "diagonal"),
    ("inertia breaking the triangle inequality", lambda: _vehicle(inertia=(1e-5, 1e-5, 5e-5)),
     "triangle inequality"),
    ("thrust-to-weight ≤ 1", lambda: _vehicle(thrust_to_weight=0.9), "thrust_to_weight must be > 1"),
    ("negative delay", lambda: _vehicle(position_delay=-0.01), "position_delay must be >= 0"),
    ("NaN parameter", lambda: _vehicle(motor_gain=float("nan")), "motor_gain must be finite"),
    ("inf parameter", lambda: _vehicle(arm=float("inf")), "arm must be finite"),
    ("wrong type (string)", lambda: _vehicle(mass="2.4"), "mass must be a number"),
    ("wrong shape", lambda: _vehicle(inertia=(1e-5, 1e-5)), "inertia must have shape (3,)"),
    ("loop period not a whole number of physics steps",
     lambda: dcjax.simulate(dcjax.crazyflie(), dcjax.casc_pid(dcjax.crazyflie()), dcjax.hover(),
                            SimConfig(dt=0.0003)), "whole number"),
    ("duration not a whole number of position periods",
     lambda: dcjax.simulate(dcjax.intel_aero(), dcjax.casc_pid(dcjax.intel_aero()),
                            dcjax.hover(), SimConfig(duration=1.01)), "duration"),
    # a config given is checked (left out, it is sized to the vehicle: test_delays)
    ("delay beyond the ring-buffer capacity",
     lambda: dcjax.simulate(dcjax.crazyflie(position_delay=0.5),
                            dcjax.casc_pid(dcjax.crazyflie()), dcjax.hover(), SimConfig()),
     "beyond the ring buffer"),
    ("a flapping moment the config would drop",
     lambda: dcjax.simulate(dcjax.crazyflie(flapping_moment=3.8e-4),
                            dcjax.comb_dc(dcjax.crazyflie()), dcjax.hover(), SimConfig()),
     "SimConfig.flapping is False"),
    ("negative gain", lambda: _replace_ctrl(kv=-1.0), "controller.kv must be > 0"),
    ("negative lead time", lambda: _replace_ctrl(comp_delta_f=-0.1), "comp_delta_f must be >= 0"),
    ("switch not 0/1", lambda: _replace_ctrl(mixer_dc=0.5), "must be 0 or 1"),
    ("NaN in a controller", lambda: _replace_ctrl(kq=float("nan")), "must be finite"),
    ("trajectory needing more thrust than the vehicle has (strict)",
     lambda: dcjax.simulate(dcjax.crazyflie(), dcjax.comb_dc(dcjax.crazyflie()),
                            dcjax.circle(radius=2.0, period=1.5), strict_feasibility=True),
     "peak thrust-to-weight"),
    ("non-positive radius", lambda: dcjax.circle(radius=0.0), "radius must be > 0"),
    ("unknown integrator", lambda: SimConfig(integrator="rk45"), "integrator must be one of"),
    ("misspelt config key", lambda: _sweep(controlers=["comb_dc"]), "did you mean 'controllers'"),
    ("misspelt axis", lambda: _sweep(grid={"delay_scal": [1.0]}), "did you mean 'delay_scale'"),
    ("unknown controller", lambda: _sweep(controllers=["comb-dc"]), "did you mean 'comb_dc'"),
    ("empty sweep axis", lambda: _sweep(grid={"delay_scale": []}), "is empty"),
    ("wrong type in a config", lambda: _sweep(grid={"delay_scale": ["x"]}), "must be a number"),
    ("axis for a family not flown", lambda: _sweep(trajectories=["figure8"],
                                                   grid={"radius": [1.0]}), "applies only to"),
    ("negative swept delay", lambda: _sweep(grid={"mixer_delay": [-0.001, 0.002]}), ">= 0"),
    ("tune bounds reversed", lambda: parse_tune({"bounds": {"lead_eta": {"low": 0.1,
                                                                         "high": 0.01}},
                                                 "train": {"trajectories": ["circle"]},
                                                 "test": {"trajectories": ["circle"]}}),
     "must be <"),
]


@pytest.mark.parametrize("what,call,fragment", BAD_INPUTS, ids=[b[0] for b in BAD_INPUTS])
def test_bad_input_is_refused_with_a_clear_message(what, call, fragment):
    with pytest.raises(DcjaxError) as info:
        call()
    assert fragment in str(info.value), str(info.value)


def test_infeasible_trajectory_warns_with_peak_thrust_to_weight():
    veh = dcjax.crazyflie()
    with pytest.warns(UserWarning, match=r"peak thrust-to-weight of 1\.\d+"):
        dcjax.simulate(veh, dcjax.comb_dc(veh), dcjax.circle(radius=1.5, period=2.0),
                       SimConfig(duration=0.2))


def test_batch_summary_excludes_and_counts_diverged():
    veh_ok, veh_bad = dcjax.crazyflie(), dcjax.crazyflie(position_delay=0.06, mixer_delay=0.012,
                                                         motor_gain=3.0)
    batch = dcjax.stack([veh_ok, veh_bad])
    cfg = SimConfig(duration=6.0)
    m = dcjax.rollout_batch(batch, dcjax.stack([dcjax.casc_pid(veh_ok)] * 2),
                            dcjax.stack([dcjax.circle()] * 2), cfg)
    s = dcjax.batch_summary(m)
    assert s["diverged"] == 1 and s["rollouts"] == 2
    assert s["mean_rmse_m"] == pytest.approx(float(m.rmse[0]))
    assert math.isfinite(s["mean_rmse_m"])


def test_cli_prints_the_message_without_traceback_and_exits_nonzero(tmp_path):
    cfg = tmp_path / "bad.toml"
    cfg.write_text('vehicles = ["crazyflie"]\ncontrolers = ["comb_dc"]\n')
    out = subprocess.run([sys.executable, "-m", "dcjax", "--no-cache", "sweep", str(cfg)],
                         capture_output=True, text=True, cwd=REPO, timeout=120)
    assert out.returncode == 2
    assert "did you mean 'controllers'" in out.stderr
    assert "Traceback" not in out.stderr
    missing = subprocess.run([sys.executable, "-m", "dcjax", "--no-cache", "tune",
                              str(tmp_path / "nope.toml")], capture_output=True, text=True,
                             cwd=REPO, timeout=120)
    assert missing.returncode == 2 and "does not exist" in missing.stderr
    assert "Traceback" not in missing.stderr


# Property-based: random valid inputs roll out finite or are flagged; invalid ones are refused.
valid_vehicles = st.fixed_dictionaries({
    "mass": st.floats(0.02, 3.0), "motor_gain": st.floats(8.0, 80.0),
    "thrust_to_weight": st.floats(1.2, 2.5), "position_delay": st.floats(0.0, 0.05),
    "mixer_delay": st.floats(0.0, 0.01), "arm": st.floats(0.03, 0.4),
    "preset": st.sampled_from(["crazyflie", "intel_aero"]),
    "controller": st.sampled_from(dcjax.CONTROLLER_NAMES),
    "radius": st.floats(0.2, 1.5), "period": st.floats(1.5, 6.0),
    "figure8": st.booleans(),
})


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(valid_vehicles)
def test_random_valid_inputs_roll_out_finite_or_flagged(d):
    base = dcjax.model.vehicle.PRESETS[d["preset"]]()
    scale = d["mass"] / float(base.mass)
    veh = dcjax.model.vehicle.PRESETS[d["preset"]](
        mass=d["mass"], inertia=tuple(np.asarray(base.inertia) * scale), arm=d["arm"],
        motor_gain=d["motor_gain"], thrust_to_weight=d["thrust_to_weight"],
        position_delay=d["position_delay"], mixer_delay=d["mixer_delay"])
    traj = (dcjax.figure_eight(width=d["radius"], height=0.3 * d["radius"], period=d["period"])
            if d["figure8"] else dcjax.circle(radius=d["radius"], period=d["period"]))
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")     # infeasible paths warn; they must still be flagged
        m = dcjax.simulate(veh, dcjax.controller(d["controller"], veh), traj,
                           SimConfig(duration=1.0))
    finite = math.isfinite(float(m.rmse)) and math.isfinite(float(m.max_err))
    assert bool(m.diverged) or (finite and float(m.max_err) <= 1.0)
    if bool(m.diverged):
        assert 0.0 < float(m.diverged_at) <= 1.0 or not finite


invalid_value = st.sampled_from([0.0, -1.0, float("nan"), float("inf"), -float("inf"), "1.0",
                                 None, [1.0, 2.0], True])


@settings(max_examples=60, deadline=None)
@given(st.sampled_from(sorted(CF)), invalid_value)
def test_random_invalid_vehicle_inputs_raise_dcjax_error_only(field, value):
    if field in ("position_delay", "mixer_delay") and value == 0.0:
        return                         # zero delay is valid
    if field == "inertia" and value in (0.0, -1.0):
        value = (value, 1e-5, 1e-5)
    try:
        _vehicle(**{field: value})
    except DcjaxError:
        return
    raise AssertionError(f"{field}={value!r} was accepted")


@settings(max_examples=40, deadline=None)
@given(st.sampled_from(["duration", "dt", "divergence_bound", "position_delay_capacity",
                        "integrator", "dtype"]), invalid_value)
def test_random_invalid_sim_config_raises_dcjax_error_only(field, value):
    with pytest.raises(DcjaxError):
        SimConfig(**{field: value})


def markdown_table() -> str:
    rows = ["| Bad input | What dcjax says |", "|---|---|"]
    for what, call, _ in BAD_INPUTS:
        try:
            call()
            msg = "(accepted!)"
        except DcjaxError as exc:
            msg = str(exc).replace("|", "\\|")
        rows.append(f"| {what} | `DcjaxError`: {msg} |")
    return "\n".join(rows)


if __name__ == "__main__":
    print(markdown_table())


def test_a_float64_request_without_64_bit_mode_fails_instead_of_running_in_float32():
    with jax.enable_x64(False):
        with pytest.raises(DcjaxError, match="float64 was asked for, but JAX runs in float32"):
            dcjax.simulate(dcjax.crazyflie(), dcjax.comb_dc(dcjax.crazyflie()), dcjax.hover(),
                           SimConfig(duration=0.1, dtype="float64"))


def test_an_unstacked_batch_leaf_is_named_with_its_shape():
    veh, ctrl, path = dcjax.crazyflie(), dcjax.comb_dc(dcjax.crazyflie()), dcjax.hover()
    with pytest.raises(DcjaxError, match=r"batch leaf \['controllers'\]\.kp has shape \(\)"):
        dcjax.rollout_batch(dcjax.stack([veh, veh]), ctrl, dcjax.stack([path, path]),
                            SimConfig(duration=0.1))
    with pytest.raises(DcjaxError, match=r"batch leaves disagree on the batch size: "
                                         r"\['controllers'\]\.kp has shape \(3,\); "
                                         r"\['trajectories'\]\.center has shape \(2, 3\)"):
        dcjax.rollout_batch(dcjax.stack([veh, veh]), dcjax.stack([ctrl] * 3),
                            dcjax.stack([path, path]), SimConfig(duration=0.1))
