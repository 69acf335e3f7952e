"""Requests are sized before anything is built: too large is one error line and exit 2; a
vehicle far outside any multirotor's range is accepted with a warning naming the range."""

import os
import resource
import subprocess
import sys

import pytest

from dcjax import DcjaxError
from dcjax.commands.cli import main
from dcjax.commands.sizing import (
    HOST_BYTES_PER_ROLLOUT,
    Size,
    check_size,
    forward_size,
    grid_rollouts,
)
from dcjax.commands.sweep import parse_sweep

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
HUGE_GRID = {"vehicles": ["crazyflie"], "controllers": ["comb_dc"],
             "grid": {"mixer_delay": {"start": 0.0, "stop": 0.01, "num": 100000},
                      "motor_gain": {"start": 10.0, "stop": 50.0, "num": 100000}}}


def _dcjax(*args, cwd):
    return subprocess.run([sys.executable, "-m", "dcjax", "--devices", "1", *args],
                          capture_output=True, text=True, cwd=cwd, timeout=120)


def test_the_count_is_the_product_of_the_axes_samples_and_groups():
    assert grid_rollouts([3, 4], None, 10) == 120
    assert grid_rollouts([3, 4], 5, 2) == 120
    assert grid_rollouts([], 7, 3) == 21
    size = forward_size(1000, 100)
    assert size.rollouts == 1000 and size.memory_bytes >= 1000 * HOST_BYTES_PER_ROLLOUT


def test_a_sweep_of_ten_billion_rollouts_is_refused_before_its_grid_is_built():
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    with pytest.raises(DcjaxError, match=r"10,000,000,000 rollouts, an estimated .* TB .*"
                                         r"--max-memory-gb"):
        parse_sweep(HUGE_GRID)
    grown_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before
    assert grown_kb < 100_000, f"peak memory grew by {grown_kb} kB while refusing"


def test_the_huge_sweep_gets_one_error_line_and_exit_2(tmp_path):
    cfg = tmp_path / "huge.toml"
    cfg.write_text('vehicles = ["crazyflie"]\ncontrollers = ["comb_dc"]\n[grid]\n'
                   'mixer_delay = { start = 0.0, stop = 0.01, num = 100000 }\n'
                   'motor_gain = { start = 10.0, stop = 50.0, num = 100000 }\n')
    out = _dcjax("sweep", str(cfg), "--out", str(tmp_path / "o"), cwd=tmp_path)
    assert out.returncode == 2, out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("dcjax: error: the sweep 'huge' makes "
                                                   "10,000,000,000 rollouts"), out.stderr
    assert "--max-memory-gb" in lines[0]
    assert not (tmp_path / "o").exists()


def test_the_limit_is_a_flag_and_every_rollout_command_checks_it(tmp_path, capsys):
    """Refused in-process (the CLI's main), before any output folder is made."""
    calls = {"the margin search": ["--max-memory-gb", "0.001", "margin", "--vehicle",
                                   "crazyflie", "--out", str(tmp_path / "m")],
             "the reproduction makes 140 rollouts": ["--max-memory-gb", "0.01", "reproduce",
                                                     "--out", str(tmp_path / "r")],
             "the tune 'tune_crazyflie'": ["--max-memory-gb", "1e-6", "tune",
                                           os.path.join(REPO, "configs", "tune_crazyflie.toml"),
                                           "--out", str(tmp_path / "t")]}
    for fragment, argv in calls.items():
        assert main(["--devices", "1", *argv]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("dcjax: error: ") and fragment in err[0], err
        assert "--max-memory-gb" in err[0]
    assert not any((tmp_path / d).exists() for d in ("m", "r", "t"))


def test_a_limit_must_be_positive():
    with pytest.raises(DcjaxError, match="--max-memory-gb must be > 0"):
        check_size("x", Size(1, 1.0), 0.0)


def test_vehicle_check_warns_far_outside_real_multirotors_and_still_accepts(tmp_path, capsys):
    odd = tmp_path / "odd.toml"
    odd.write_text('base = "crazyflie"\nmotor_gain = 1e30\nmixer_delay = 5.0\n')
    assert main(["--devices", "1", "vehicle", "check", str(odd)]) == 0
    out = capsys.readouterr()
    assert "ok" in out.out
    warnings = out.err.strip().splitlines()
    assert len(warnings) == 2, out.err
    assert "motor_gain = 1e+30 1/s is outside the range of real multirotors (2 to 500 1/s)" \
        in warnings[0]
    assert "mixer_delay = 5 s is outside" in warnings[1] and "(0 to 0.1 s)" in warnings[1]
    plant = os.path.join(REPO, "configs", "cf21_nanobench_plant.toml")
    assert main(["--devices", "1", "vehicle", "check", plant]) == 0
    assert capsys.readouterr().err == ""
