"""`dcjax identify` as a command: its config refused key by key, a refused plant that keeps
the fit, and the CLI end to end on the shipped NanoBench excerpts."""

import json
import os
import subprocess
import sys

import jax.numpy as jnp
import numpy as np
import pytest

from dcjax.commands.identify import identify, load_identify, parse_identify
from dcjax.errors import DcjaxError
from dcjax.sysid import shooting
from dcjax.sysid.fit import (
    channel_variance,
    read_logs,
)

DATA = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "data")
EXCERPTS = [os.path.join(DATA, "nanobench_B2_circle_fast_rep1_excerpt.csv"),
            os.path.join(DATA, "nanobench_B3_figure8_fast_rep1_excerpt.csv")]
# One config for the in-process and the CLI run below, so that the second finds the first's
# programs in the run's compilation cache (the suite's time is mostly compilation).
EXCERPT_CONFIG = f"""
name = "excerpt"
free = ["mixer_delay", "motor_gain", "thrust_scale", "flapping_moment", "drag_coeff"]
[logs]
train = ["{EXCERPTS[0]}"]
test = ["{EXCERPTS[1]}"]
[model]
skip = 0.3
[fit]
steps = 20
grid = {{ mixer_delay = {{ start = 0.0, stop = 0.02, num = 3 }}, motor_time_constant = [0.03, 0.06] }}
"""


@pytest.mark.parametrize("raw, message", [
    ({"logs": {"train": ["x.csv"]}, "fre": ["mixer_delay"]}, "fre"),
    ({"logs": {"train": ["x.csv"]}, "free": ["mass"]}, "free must be"),
    ({"logs": {"train": ["x.csv"]}, "motor_order": [1, 2, 3, 3]}, "motor_order"),
    ({"logs": {"test": ["x.csv"]}}, "train"),
    ({"logs": {"train": []}}, "logs.train is empty"),
    ({"logs": {"train": [{"path": "x.csv", "until": 3}]}}, "until"),
    ({"logs": {"train": ["x.csv"]}, "fit": {"mode": "sideways"}}, "fit.mode"),
    ({"logs": {"train": ["x.csv"]}, "fit": {"loss": "l1"}}, "fit.loss"),
    ({"logs": {"train": ["x.csv"]}, "model": {"command_hold": -0.002}}, "model.command_hold"),
    ({"logs": {"train": ["x.csv"]}, "model": {"window": 0.001}}, "model.window"),
    ({"logs": {"train": ["x.csv"]}, "model": {"command_map": "linear"}}, "command_map"),
    ({"logs": {"train": ["x.csv"]}, "model": {"gyro_lowpass_hz": 600.0}}, "model.gyro_lowpass_hz"),
    ({"logs": {"train": ["x.csv"]}, "model": {"acc_lowpass_hz": -30.0}}, "model.acc_lowpass_hz"),
    ({"logs": {"train": ["x.csv"]}, "fit": {"grid": {"mixer_delay": [0.0, 0.2]}}}, "max_delay"),
])
def test_bad_identify_configs_name_the_key(raw, message):
    with pytest.raises(DcjaxError, match=message):
        parse_identify(raw)


def test_a_plant_no_vehicle_can_have_keeps_the_fit_and_writes_no_plant_toml(tmp_path,
                                                                            monkeypatch):
    """When the estimates make no valid vehicle (a freed inertia fitted on NanoBench broke the
    triangle inequality), identify.json and the plots are still written, plant.toml is not,
    and the error says both."""
    import dcjax.commands.identify as identify_module

    def refuse(*_args):
        raise DcjaxError("inertia [4.1e-05, 3.7e-05, 1.3e-04] violates the triangle inequality")

    monkeypatch.setattr(identify_module, "plant_vehicle", refuse)
    cfg = tmp_path / "id.toml"
    cfg.write_text(EXCERPT_CONFIG)
    spec = load_identify(str(cfg))
    with pytest.raises(DcjaxError, match="no plant.toml .*triangle inequality.*identify.json and "
                                         "the plots are in"):
        identify(spec, str(tmp_path), progress=False)
    result = json.loads((tmp_path / "identify.json").read_text())
    assert result["plant"] is None and "triangle inequality" in result["plant_refused"]
    assert set(result["estimates"]) >= {"mixer_delay", "motor_time_constant"}
    assert not (tmp_path / "plant.toml").exists()
    for name in ("loss_surface.png", "per_log.png", "fit_test.png"):
        assert (tmp_path / name).stat().st_size > 0


def test_cli_identify_then_evaluate_on_the_shipped_excerpts(tmp_path):
    """End to end on the two 4 s NanoBench excerpts: files written, a plant.toml the other
    commands accept (the flapping moment included), and --evaluate of it reproduces the fit's
    own NRMSE."""
    cfg = tmp_path / "id.toml"
    cfg.write_text(EXCERPT_CONFIG)
    out = tmp_path / "out"
    env = dict(os.environ)
    run = lambda *args: subprocess.run(  # noqa: E731
        [sys.executable, "-m", "dcjax", "identify", str(cfg), "--out",
         str(out), "--no-progress", *args], capture_output=True, text=True, env=env, timeout=300)
    done = run()
    assert done.returncode == 0, done.stderr
    result = json.loads((out / "identify.json").read_text())
    assert set(result["estimates"]) == {"mixer_delay", "motor_gain", "motor_time_constant",
                                        "thrust_scale", "flapping_moment", "drag_coeff"}
    assert [p["set"] for p in result["per_log"]] == ["train", "test"]
    assert set(result["test_nrmse"]) == set(shooting.CHANNELS)
    # each log's profiled bias, and its torque J·β (the inertia is not free here: the base's)
    inertia = np.asarray(load_identify(str(cfg)).vehicle.inertia)
    for p in result["per_log"]:
        beta = np.array(p["bias"]["angular_acceleration_rad_s2"])
        np.testing.assert_allclose(p["bias"]["torque_Nm"], inertia * beta, rtol=1e-12)
        assert p["command_shift_s"] == pytest.approx(0.5e-3)      # 100 Hz logs, 500 Hz mixer
    assert set(result["test_nrmse_train_bias"]) == set(shooting.CHANNELS)
    assert result["test_nrmse_train_bias"] != result["test_nrmse"]
    # the RMSE in SI units is the NRMSE times the set's own standard deviation
    spec = load_identify(str(cfg))
    std = np.sqrt(channel_variance(shooting.stack_windows(read_logs(spec, spec.train))))
    for c, sd in zip(shooting.CHANNELS, std):
        assert result["train_rmse"][c] == pytest.approx(result["train_nrmse"][c] * sd, rel=1e-9)
    for name in ("plant.toml", "loss_surface.png", "per_log.png", "fit_test.png"):
        assert (out / name).stat().st_size > 0
    # the Python function: the same fit, in float64 whatever JAX's global mode, nothing written
    import dcjax

    before = sorted(tmp_path.rglob("*"))
    fitted = dcjax.identify(str(cfg))
    assert sorted(tmp_path.rglob("*")) == before
    assert fitted.estimates == pytest.approx(result["estimates"], rel=1e-9)
    assert fitted.vehicle.mixer_delay.dtype == jnp.float64
    from dcjax.commands.vehicle_file import load_vehicle
    plant = load_vehicle(str(out / "plant.toml"), dtype=jnp.float64)
    assert float(plant.mixer_delay) == pytest.approx(result["estimates"]["mixer_delay"])
    assert float(plant.flapping_moment) == pytest.approx(result["estimates"]["flapping_moment"])
    # the drag, in closed form from the accelerometer's body x, y: a Crazyflie's ~0.01 N s/m
    assert float(plant.drag_coeff) == pytest.approx(result["estimates"]["drag_coeff"])
    assert 0.005 < result["estimates"]["drag_coeff"] < 0.03, result["estimates"]
    r2 = result["drag_fit"]["r2_per_log"]      # the figure-eight's 4 s sweep its velocity
    assert r2["nanobench_B3_figure8_fast_rep1_excerpt"] > 0.8, r2
    # the notes speak of this run only: its settings (no IMU filter in this config), nothing
    # measured on other data
    notes = " ".join(result["notes"])
    assert "No IMU filter modelled" in notes and "NanoBench" not in notes
    assert "50 ms windows" in notes
    assert float(plant.flapping_moment) != 0.0     # so --evaluate below must fly it to agree
    done = run("--evaluate", str(out / "plant.toml"))
    assert done.returncode == 0, done.stderr
    scored = json.loads((out / "evaluate.json").read_text())
    for c in shooting.CHANNELS:
        assert scored["train_nrmse"][c] == pytest.approx(result["train_nrmse"][c], rel=1e-6)
        assert scored["test_rmse"][c] == pytest.approx(result["test_rmse"][c], rel=1e-6)
