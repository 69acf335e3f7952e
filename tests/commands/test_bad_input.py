"""Bad input at the command line, by class: each gets one `dcjax: error:` line and exit 2 (or
the documented warning) before any work, and a run's outputs are replaced whole."""

import os
import subprocess
import sys

import pytest

from dcjax.commands.cli import main
from dcjax.commands.outputs import replaced_folder, writable_folder
from dcjax.errors import DcjaxError

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
NANOBENCH_EXCERPT = os.path.join(REPO, "tests", "data", "nanobench_B2_circle_fast_rep1_excerpt.csv")


def one_error(capsys, argv, pattern):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("dcjax: error: "), err
    assert pattern in err[0], err[0]


@pytest.fixture
def a_file(tmp_path):
    path = tmp_path / "a_file"
    path.write_text("x")
    return path


COMMANDS_WITH_OUT = [
    ["sweep", os.path.join(REPO, "sweeps", "monte_carlo.toml")],
    ["tune", os.path.join(REPO, "configs", "tune_crazyflie.toml")],
    ["margin"],
    ["identify", os.path.join(REPO, "configs", "identify_nanobench.toml")],
    ["replay", os.path.join(REPO, "configs", "replay_nanobench.toml")],
    ["reproduce"],
]


@pytest.mark.parametrize("argv", COMMANDS_WITH_OUT, ids=lambda a: a[0])
def test_an_out_that_is_a_file_or_below_one_is_refused_before_any_work(argv, a_file, capsys):
    one_error(capsys, argv + ["--out", str(a_file)], "is a file, not a folder")
    one_error(capsys, argv + ["--out", str(a_file / "below")], "is below a file")


def test_an_out_that_cannot_be_written_is_refused(capsys):
    one_error(capsys, ["margin", "--out", "/proc/dcjax-out"], "cannot be written")
    one_error(capsys, ["bench", "--out", "/proc"], "is a folder, not a file")


def test_the_write_check_leaves_nothing_behind(tmp_path):
    out = tmp_path / "new" / "folder"
    writable_folder(str(out))
    assert os.listdir(tmp_path) == []               # the folders it made are gone again
    out.mkdir(parents=True)
    writable_folder(str(out))
    assert out.is_dir() and os.listdir(out) == []
    with pytest.raises(DcjaxError, match="is a file"):
        writable_folder(__file__)


@pytest.mark.parametrize("argv, pattern", [
    (["margin", "--bogus"], "unrecognized arguments: --bogus"),
    (["sweep"], "the following arguments are required: config"),
    (["sweep", "x.toml", "--chunk-size", "0"], "--chunk-size: must be >= 1, got 0"),
    (["sweep", "x.toml", "--chunk-size", "-3"], "--chunk-size: must be >= 1, got -3"),
    (["--devices", "0", "margin"], "--devices: must be >= 1, got 0"),
    (["--max-memory-gb", "0", "margin"], "--max-memory-gb: must be a finite number > 0"),
    (["--max-memory-gb", "nan", "margin"], "--max-memory-gb: must be a finite number > 0"),
])
def test_argument_errors_are_one_line(argv, pattern, capsys):
    one_error(capsys, argv, pattern)


@pytest.mark.parametrize("command, body", [
    ("replay", 'name = 1\n[logs]\nflights = ["x.csv"]\n'),
    ("identify", 'name = 1\n[logs]\ntrain = ["x.csv"]\n'),
    ("sweep", 'name = ["a"]\nvehicles = ["crazyflie"]\n'),
    ("sweep", 'description = 5\nvehicles = ["crazyflie"]\n'),
])
def test_a_name_of_the_wrong_type_is_refused(command, body, tmp_path, capsys):
    cfg = tmp_path / "bad.toml"
    cfg.write_text(body)
    one_error(capsys, [command, str(cfg)], "must be a")


def test_a_closed_pipe_ends_quietly():
    out = subprocess.run(f"{sys.executable} -m dcjax vehicle show crazyflie | head -1",
                         shell=True, capture_output=True, text=True, cwd=REPO, timeout=120)
    assert out.stdout.startswith("# dcjax vehicle file") and "Traceback" not in out.stderr, out


def test_a_cut_last_row_is_dropped_with_one_warning_and_a_header_only_log_refused(tmp_path,
                                                                                    capsys):
    text = open(NANOBENCH_EXCERPT).read()
    cut = tmp_path / "cut.csv"
    cut.write_text(text[:len(text) - 200])          # the last row loses its last fields
    rows = text.count("\n")
    assert main(["log", "info", str(cut)]) == 0
    captured = capsys.readouterr()
    warnings = [line for line in captured.err.splitlines() if line.startswith("dcjax: warning:")]
    assert len(warnings) == 1 and "is cut short" in warnings[0] and "dropped" in warnings[0]
    assert f"row {rows}" in warnings[0] or f"row {rows + 1}" in warnings[0], warnings
    header = tmp_path / "header.csv"
    header.write_text(text.splitlines()[0] + "\n")
    one_error(capsys, ["log", "info", str(header)], "has a header but no rows")


def test_replay_segment_bounds_must_lie_inside_the_log(tmp_path, capsys):
    from dcjax.sysid.replaylog import load_replay_flight

    with pytest.raises(DcjaxError, match=r"stop = 99 s lies outside the log \(the log spans 0 "):
        load_replay_flight(NANOBENCH_EXCERPT, start=1.0, stop=99.0)
    with pytest.raises(DcjaxError, match="start = -1 s lies outside the log"):
        load_replay_flight(NANOBENCH_EXCERPT, start=-1.0, stop=2.0)
    with pytest.raises(DcjaxError, match="start = 3 s must be before stop = 2 s"):
        load_replay_flight(NANOBENCH_EXCERPT, start=3.0, stop=2.0)


def test_a_vehicle_file_far_outside_any_multirotor_warns_in_every_command(tmp_path):
    from dcjax.commands.config import parse_vehicle

    heavy = tmp_path / "heavy.toml"
    heavy.write_text('base = "crazyflie"\nmass = 1000.0\n')
    with pytest.warns(UserWarning, match="heavy.toml: mass = 1000 kg is outside the range"):
        parse_vehicle("vehicles[0]", str(heavy))


def test_outputs_are_replaced_whole_and_a_failed_run_leaves_the_earlier_ones(tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    (out / "old_plot.png").write_text("an earlier run's")
    stale = tmp_path / "run.tmp-999999999"          # left by a killed run (no such process)
    stale.mkdir()
    with replaced_folder(str(out)) as stage:
        assert os.path.dirname(stage) == str(tmp_path)
        (tmp_path / os.path.basename(stage) / "result.json").write_text("{}")
        assert (out / "old_plot.png").exists()       # untouched until the run has written all
    assert sorted(os.listdir(out)) == ["result.json"]
    assert sorted(os.listdir(tmp_path)) == ["run"]   # no stage, no stale folder left
    with pytest.raises(RuntimeError):
        with replaced_folder(str(out)) as stage:
            (tmp_path / os.path.basename(stage) / "half.json").write_text("{")
            raise RuntimeError("killed")
    assert sorted(os.listdir(out)) == ["result.json"] and sorted(os.listdir(tmp_path)) == ["run"]


def test_a_ulog_cut_short_is_refused_saying_where_it_ends(tmp_path, capsys):
    pytest.importorskip("pyulog")
    whole = os.path.join(REPO, "tests", "data", "px4_sample_log_small.ulg")
    half = tmp_path / "half.ulg"
    half.write_bytes(open(whole, "rb").read()[:460000])
    one_error(capsys, ["log", "info", str(half)], "ends early: it is cut inside a message")
    assert main(["log", "info", whole]) == 0


def test_nan_in_the_vicon_pose_names_the_column_and_rows(tmp_path, capsys):
    import csv

    rows = list(csv.DictReader(open(NANOBENCH_EXCERPT)))
    for r in rows[100:103]:
        r["px"] = "nan"
    bad = tmp_path / "nan_vicon.csv"
    with open(bad, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    cfg = tmp_path / "replay.toml"
    cfg.write_text(f'[logs]\nflights = [{{ path = "{bad}", start = 0.5, stop = 2.5 }}]\n')
    one_error(capsys, ["replay", str(cfg), "--out", str(tmp_path / "o")],
              "nan_vicon: column 'px' is empty or not a number in the segment at rows 102, 103")
