"""Vehicle files: written, read back, based on another, refused with the file, key and value."""

import os
import tomllib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import dcjax
from dcjax import DcjaxError, SimConfig
from dcjax.commands.cli import main
from dcjax.commands.sweep import parse_sweep, run_sweep
from dcjax.commands.tune import parse_tune
from dcjax.commands.vehicle_file import load_vehicle, vehicle_toml

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
# A batch padded for the devices runs the same float32 program per row as a single rollout,
# but XLA fuses a batched program differently: measured up to 1.7e-5 relative (0.2 s rollouts,
# 1 mm RMSE), as in test_sweep.SWEEP_RTOL.
BATCH_RTOL = 1e-4
# ... and an absolute floor for the tiniest errors: 1e-7 m, measured 2.7e-8 m at 0.2 mm RMSE.
BATCH_ATOL = 1e-7
SHORT = 0.2       # s: rollouts in the runner and fuzz tests (10 position ticks of the Aero)



def _leaves_equal(a, b):
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    return (jax.tree.structure(a) == jax.tree.structure(b)
            and all(np.asarray(x).dtype == np.asarray(y).dtype
                    and np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(la, lb)))


# ---- vehicle files ------------------------------------------------------------------------------

@pytest.mark.parametrize("make", [dcjax.crazyflie, dcjax.intel_aero])
@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_a_shown_vehicle_file_loads_back_to_exactly_the_same_vehicle(tmp_path, make, dtype):
    veh = make(dtype=dtype, mass=0.0371 if make is dcjax.crazyflie else 2.53, motor_gain=17.3)
    path = tmp_path / "v.toml"
    path.write_text(vehicle_toml(veh))
    back = load_vehicle(str(path), dtype=dtype)
    assert _leaves_equal(veh, back), (veh, back)
    text = path.read_text()
    for key in ("mass", "inertia", "motor_gain", "mixer_delay", "position_hz"):
        assert f"\n{key} = " in text
    assert "# kg:" in text and "# 1/s:" in text and "Table 5.1" in text


def test_a_base_file_holds_only_the_differences(tmp_path):
    (tmp_path / "heavy.toml").write_text('base = "crazyflie"\nmass = 0.040\n')
    (tmp_path / "slow.toml").write_text('base = "heavy.toml"\nmotor_gain = 12.0\nname = "slow"\n')
    slow = load_vehicle(str(tmp_path / "slow.toml"))
    expected = dcjax.crazyflie(mass=0.040, motor_gain=12.0, name="slow")
    assert _leaves_equal(slow, expected)
    heavy = load_vehicle(str(tmp_path / "heavy.toml"))
    assert heavy.name == "crazyflie" and float(heavy.mass) == pytest.approx(0.040)


BAD_FILES = [
    ("unknown key", 'base = "crazyflie"\nmas = 0.04\n', ["'mas'", "did you mean 'mass'"]),
    ("missing base", 'base = "nope.toml"\nmass = 0.04\n', ["'nope.toml'", "neither a preset"]),
    ("non-physical", 'base = "crazyflie"\nmass = -0.04\n', ["mass must be > 0", "-0.04"]),
    ("loop rates", 'base = "crazyflie"\nattitude_hz = 300.0\n',
     ["attitude period", "whole number"]),
    ("no base, incomplete", 'mass = 0.04\n', ["no base", "'arm'"]),
    ("wrong type", 'base = "crazyflie"\nmass = "heavy"\n', ["mass must be a number", "heavy"]),
]


@pytest.mark.parametrize("what,text,fragments", BAD_FILES, ids=[b[0] for b in BAD_FILES])
def test_a_bad_vehicle_file_names_the_file_the_key_and_the_value(tmp_path, what, text,
                                                                   fragments):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(DcjaxError) as info:
        load_vehicle(str(path))
    msg = str(info.value)
    assert "bad.toml" in msg
    for fragment in fragments:
        assert fragment in msg, msg


def test_vehicle_cli_shows_checks_and_refuses_with_one_error_line(tmp_path, capsys):
    """The `vehicle` command through the CLI's main (a process of its own is tested for the
    traceback-free error in sim/test_validation.py)."""
    assert main(["vehicle", "show", "intel_aero"]) == 0
    shown = capsys.readouterr().out
    assert tomllib.loads(shown)["mass"] == pytest.approx(2.4)
    (tmp_path / "a.toml").write_text(shown)
    assert main(["vehicle", "check", str(tmp_path / "a.toml")]) == 0
    assert "ok" in capsys.readouterr().out
    (tmp_path / "b.toml").write_text('base = "crazyflie"\nmotor_gian = 3.0\n')
    assert main(["vehicle", "check", str(tmp_path / "b.toml")]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("dcjax: error:") and "motor_gain" in lines[0]


def test_an_edited_vehicle_file_flies_in_a_sweep_and_a_tune(tmp_path):
    """The chain: show a preset, edit mass and motor gain, sweep it beside the preset, tune it.
    (Mass alone would not do: a controller built for the vehicle scales its force with the
    mass, so the closed loop's error is the same to the last bit on some processors.)"""
    text = vehicle_toml(dcjax.crazyflie()).replace("mass = 0.033 ", "mass = 0.045 ") \
        .replace("motor_gain = 20.0 ", "motor_gain = 12.0 ")
    (tmp_path / "my.toml").write_text(text)
    raw = {"vehicles": ["my.toml", "crazyflie"], "controllers": ["diff_flat"],
           "trajectories": ["figure8"], "duration": 1.0, "grid": {"position_delay": [0.01]}}
    spec = parse_sweep(raw, config_dir=str(tmp_path))
    run_sweep(spec, str(tmp_path / "out"), progress=False)
    import csv

    with open(tmp_path / "out" / "results.csv") as f:
        rows = {r["vehicle"]: r for r in csv.DictReader(f)}
    assert float(rows["my.toml"]["plant_mass"]) == pytest.approx(0.045)
    assert float(rows["crazyflie"]["plant_mass"]) == pytest.approx(0.033)
    heavy = dcjax.crazyflie(mass=0.045, motor_gain=12.0)
    m = dcjax.simulate(heavy, dcjax.diff_flat(heavy), dcjax.figure_eight(), SimConfig(duration=1.0))
    assert float(rows["my.toml"]["rmse_m"]) == pytest.approx(float(m.rmse), rel=1e-4)
    assert rows["my.toml"]["rmse_m"] != rows["crazyflie"]["rmse_m"]
    t = parse_tune({"vehicle": "my.toml", "controller": "mixer_dc", "duration": 0.5,
                    "train": {"trajectories": ["figure8"]}, "test": {"trajectories": ["circle"]},
                    "optimizer": {"iterations": 1}}, config_dir=str(tmp_path))
    assert float(t.base.mass) == pytest.approx(0.045) and t.vehicle == "my.toml"


# ---- the vocabulary -------------------------------------------------------------------------------

