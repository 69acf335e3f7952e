"""The examples run: each script in examples/ exits 0 and its own checks hold (the gradient
against central differences); CI runs them through this test."""

import os
import subprocess
import sys

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def run_example(name: str, out_dir) -> str:
    """Run examples/<name> with its outputs in out_dir; its standard output."""
    env = {**os.environ, "DCJAX_EXAMPLES_OUT": str(out_dir)}
    out = subprocess.run([sys.executable, os.path.join(REPO, "examples", name)],
                         capture_output=True, text=True, cwd=REPO, env=env, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    return out.stdout


def test_getting_started_runs_and_its_gradient_matches_finite_differences(tmp_path):
    stdout = run_example("getting_started.py", tmp_path)
    assert "(autodiff)" in stdout and "Δ_η =   30 ms" in stdout, stdout
    assert (tmp_path / "getting_started.png").stat().st_size > 0


def test_replay_a_flight_replays_the_shipped_excerpt_and_writes_its_plot(tmp_path):
    stdout = run_example("replay_a_flight.py", tmp_path)
    assert "flown by crazyflie_pid" in stdout and "ratio" in stdout, stdout
    written = tmp_path / "replay_a_flight"
    assert (written / "replay.json").exists()
    assert (written / "nanobench_B3_figure8_fast_rep1_excerpt.png").stat().st_size > 0


def test_the_readmes_python_block_runs_top_to_bottom_in_a_fresh_process():
    """As a notebook user pastes it: no file from an earlier CLI step, what it prints checked."""
    with open(os.path.join(REPO, "README.md"), encoding="utf-8") as f:
        text = f.read()
    block = text.split("```python\n", 1)[1].split("```", 1)[0]
    out = subprocess.run([sys.executable, "-c", block], capture_output=True, text=True,
                         cwd=REPO, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    lines = out.stdout.splitlines()
    assert lines[0].endswith(" cm") and "'diverged': 0" in lines[1], out.stdout
    assert float(lines[2]) != 0.0                      # the forward-mode gradient
    assert lines[3].startswith("<dcjax sweep result: rows [2 records]"), out.stdout

