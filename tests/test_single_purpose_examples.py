"""The single-purpose examples (examples/*.py, one idea each, under 40 lines): each runs as a
script and what it prints holds (a separate file from test_examples.py, so that the suite's two
workers share the examples)."""

from test_examples import run_example


def test_the_motor_step_response_follows_its_closed_form_after_each_dead_time(tmp_path):
    stdout = run_example("motor_step_response.py", tmp_path)
    gaps = [float(line.rsplit(" ", 1)[1]) for line in stdout.splitlines()]
    assert len(gaps) == 3 and max(gaps) < 1e-5, stdout
    assert (tmp_path / "motor_step_response.png").stat().st_size > 0


def test_the_delay_sweep_prints_its_rows_and_plots_them(tmp_path):
    stdout = run_example("delay_sweep.py", tmp_path)
    assert stdout.count("casc_pid") == 7 and stdout.count("comb_dc") == 7, stdout
    assert (tmp_path / "delay_sweep.png").stat().st_size > 0


def test_the_gradient_example_checks_itself_against_central_differences(tmp_path):
    stdout = run_example("gradient_of_rmse.py", tmp_path)
    assert stdout.count("central differences") == 3, stdout


def test_the_tune_example_lowers_both_rmses(tmp_path):
    stdout = run_example("tune_compensation.py", tmp_path)
    for line in stdout.splitlines()[1:]:
        before, after = (float(x) for x in line.split("RMSE ")[1].split(" cm")[0].split(" → "))
        assert after < before, line


def test_the_margin_example_reads_a_vehicle_file(tmp_path):
    stdout = run_example("margin_of_a_vehicle_file.py", tmp_path)
    assert "Comb. DC" in stdout and "Δ_η up to" in stdout, stdout


def test_identify_then_replay_on_the_shipped_excerpts(tmp_path):
    stdout = run_example("identify_and_replay.py", tmp_path)
    assert "ratio" in stdout, stdout
    assert (tmp_path / "identify_and_replay" / "plant.toml").exists()
