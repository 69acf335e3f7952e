"""The examples run: each script in examples/ exits 0 and its own checks hold (the gradient
against central differences); CI runs them through this test."""

import os
import subprocess
import sys

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_getting_started_runs_and_its_gradient_matches_finite_differences(tmp_path):
    env = {**os.environ, "DCJAX_EXAMPLES_OUT": str(tmp_path)}
    out = subprocess.run([sys.executable, os.path.join(REPO, "examples", "getting_started.py")],
                         capture_output=True, text=True, cwd=REPO, env=env, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "(autodiff)" in out.stdout and "Δ_η =   30 ms" in out.stdout, out.stdout
    assert (tmp_path / "getting_started.png").stat().st_size > 0


def test_replay_a_flight_replays_the_shipped_excerpt_and_writes_its_plot(tmp_path):
    env = {**os.environ, "DCJAX_EXAMPLES_OUT": str(tmp_path)}
    out = subprocess.run([sys.executable, os.path.join(REPO, "examples", "replay_a_flight.py")],
                         capture_output=True, text=True, cwd=REPO, env=env, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "flown by crazyflie_pid" in out.stdout and "ratio" in out.stdout, out.stdout
    written = tmp_path / "replay_a_flight"
    assert (written / "replay.json").exists()
    assert (written / "nanobench_B3_figure8_fast_rep1_excerpt.png").stat().st_size > 0
