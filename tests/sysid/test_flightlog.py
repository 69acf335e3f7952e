"""Flight logs at the boundary: the NanoBench excerpts load in SI units, and every kind of bad
log is refused naming the file, the column and the rows.

The excerpts in tests/data/ are 4 s of two NanoBench flights (BSD-3, tests/data/NANOBENCH_LICENSE).
"""

import os

import numpy as np
import pytest

from dcjax import DcjaxError
from dcjax.model.vehicle import GRAVITY
from dcjax.sysid.flightlog import load_log, longest_run

DATA = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "data")
CIRCLE = os.path.join(DATA, "nanobench_B2_circle_fast_rep1_excerpt.csv")
FIGURE8 = os.path.join(DATA, "nanobench_B3_figure8_fast_rep1_excerpt.csv")


def test_nanobench_excerpts_load_in_si_units():
    for path in (CIRCLE, FIGURE8):
        log = load_log(path)
        n = len(log.t)
        assert n == 400 and log.t[0] == 0.0 and np.all(np.diff(log.t) > 0)
        assert np.median(np.diff(log.t)) == pytest.approx(0.01, rel=1e-3)    # 100 Hz
        assert log.gyro_b.shape == log.acc_b.shape == log.pos.shape == (n, 3)
        assert log.motors.shape == log.quat.shape == (n, 4)
        np.testing.assert_allclose(np.linalg.norm(log.quat, axis=1), 1.0, atol=1e-3)
        first, stop = log.flight
        # in flight the body-z specific force is about g (m/s², from the log's g)
        assert np.median(log.acc_b[first:stop, 2]) == pytest.approx(GRAVITY, rel=0.1)
        assert 3.0 < float(np.median(log.vbat)) < 4.3
    circle = load_log(CIRCLE)
    assert circle.flight == (25, 400), "the excerpt starts 25 rows before take-off"


def test_longest_run():
    assert longest_run(np.array([1, 1, 0, 1, 1, 1, 0], bool)) == (3, 6)
    assert longest_run(np.zeros(4, bool)) == (0, 0)


def _write_variant(tmp_path, edit, name="bad.csv"):
    with open(CIRCLE) as f:
        lines = f.read().splitlines()
    header = lines[0].split(",")
    rows = [line.split(",") for line in lines[1:]]
    edit(header, rows)
    path = tmp_path / name
    path.write_text("\n".join(",".join(r) for r in [header] + rows) + "\n")
    return str(path)


def _col(header, name):
    return header.index(name)


def _drop_column(header, rows):
    k = _col(header, "imu_gyro_y")
    del header[k]
    for r in rows:
        del r[k]


def _time_backwards(header, rows):
    k = _col(header, "t")
    rows[40][k], rows[41][k] = rows[41][k], rows[40][k]


def _nan(header, rows):
    rows[7][_col(header, "imu_acc_z")] = "nan"
    rows[9][_col(header, "imu_acc_z")] = ""


def _grounded(header, rows):
    for r in rows:
        r[_col(header, "motor_motor_m3")] = "0.0"


def _acc_in_m_s2(header, rows):          # a log whose accelerometer is already in m/s²
    for r in rows:
        k = _col(header, "imu_acc_z")
        r[k] = repr(float(r[k]) * 20.0)


def _not_a_number(header, rows):
    rows[3][_col(header, "pwr_pm_vbat")] = "4.1V"


def _quat(header, rows):
    rows[12][_col(header, "qw")] = "2.0"


BAD_LOGS = [
    ("missing column", _drop_column, ["lacks column", "'imu_gyro_y'"]),
    ("time not increasing", _time_backwards, ["'t' must increase strictly", "row 42"]),
    ("NaNs", _nan, ["'imu_acc_z'", "empty or NaN", "rows 9, 11"]),
    ("no flight segment", _grounded, ["no flight segment", "motor_motor_m3"]),
    ("units out of range", _acc_in_m_s2, ["'imu_acc_z' is outside", "check its units"]),
    ("not a number", _not_a_number, ["'pwr_pm_vbat', row 5", "is not a number"]),
    ("quaternion not unit", _quat, ["not unit", "row 14"]),
]


@pytest.mark.parametrize("what,edit,fragments", BAD_LOGS, ids=[b[0] for b in BAD_LOGS])
def test_a_bad_log_names_the_file_the_column_and_the_rows(tmp_path, what, edit, fragments):
    path = _write_variant(tmp_path, edit)
    with pytest.raises(DcjaxError) as info:
        load_log(path)
    msg = str(info.value)
    assert "bad.csv" in msg
    for fragment in fragments:
        assert fragment in msg, msg


def test_unknown_format_and_missing_file_are_refused(tmp_path):
    with pytest.raises(DcjaxError, match="format must be one of"):
        load_log(CIRCLE, fmt="px4")
    with pytest.raises(DcjaxError, match="does not exist"):
        load_log(str(tmp_path / "nope.csv"))
    with pytest.raises(DcjaxError, match="did you mean 'gyro'"):
        load_log(CIRCLE, columns={"gyr": ("a", "b", "c")})
