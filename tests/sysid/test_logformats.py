"""Binary flight logs: the Crazyflie micro-SD deck's format (versions 1 and 2, CRC checked) and
PX4 ULog, read into FlightLogs whose pose and battery are optional, and `dcjax log info`."""

import os
import re
import struct
import zlib

import numpy as np
import pytest

from dcjax import DcjaxError
from dcjax.commands.cli import main
from dcjax.commands.identify import identify, parse_identify
from dcjax.model.vehicle import GRAVITY
from dcjax.sysid import loginfo
from dcjax.sysid.flightlog import load_log
from dcjax.sysid.usd import read_usd

DATA = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "data")
USD = os.path.join(DATA, "crazyflie_usd_log10_excerpt")
ULOG = os.path.join(DATA, "px4_sample_log_small.ulg")
HEADER_BYTES = 129            # the excerpt's header: magic, version, one event type of 10
RECORD = struct.Struct("<HQ6f4I")


def _records(data, n):
    """The first n records decoded one by one with `struct`, independently of the reader."""
    return [RECORD.unpack_from(data, HEADER_BYTES + k * RECORD.size) for k in range(n)]


def _with_crc(body: bytes) -> bytes:
    return body + struct.pack("<I", zlib.crc32(body))


def test_version_2_decodes_as_struct_does_record_by_record():
    data = open(USD, "rb").read()
    log = read_usd(USD)
    assert log.version == 2 and [e.name for e in log.events] == ["fixedFrequency"]
    names = [n for n, _ in log.events[0].variables]
    assert names == ["acc.x", "acc.y", "acc.z", "gyro.x", "gyro.y", "gyro.z",
                     "motor.m1", "motor.m2", "motor.m3", "motor.m4"]
    for k, rec in enumerate(_records(data, 50)):
        assert log.times["acc.x"][k] == pytest.approx(rec[1] * 1e-6, abs=0)
        assert [log.values[n][k] for n in names] == pytest.approx(rec[2:], rel=1e-7)
    assert log.times["gyro.x"].size == 3000
    assert np.median(np.diff(log.times["gyro.x"])) == pytest.approx(0.99e-3, rel=0.01)   # ~1 kHz


def test_version_1_has_millisecond_time_stamps():
    data = open(USD, "rb").read()
    body = bytearray(data[:HEADER_BYTES])
    struct.pack_into("<H", body, 1, 1)
    v1 = struct.Struct("<HI6f4I")
    for rec in _records(data, 200):
        body += v1.pack(rec[0], rec[1] // 1000, *rec[2:])
    log = _read_bytes(_with_crc(bytes(body)))
    assert log.version == 1 and log.times["gyro.z"].size == 200
    np.testing.assert_allclose(log.times["gyro.z"][:3],
                               [r[1] // 1000 * 1e-3 for r in _records(data, 3)])


def _read_bytes(blob, name="log"):
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        path = os.path.join(d, name)
        with open(path, "wb") as f:
            f.write(blob)
        return read_usd(path)


@pytest.mark.parametrize("damage, message", [
    (lambda d: d[:-100], "CRC32 mismatch"),                                  # cut short
    (lambda d: d[:500] + bytes([d[500] ^ 0xFF]) + d[501:], "CRC32 mismatch"),  # one bit flipped
    (lambda d: _with_crc(d[:HEADER_BYTES + 10 * RECORD.size + 7]), "truncated record"),
    (lambda d: _with_crc(d[:60]), "truncated header"),
    (lambda d: _with_crc(b"\xab" + d[1:-4]), "magic byte 0xAB"),
    (lambda d: _with_crc(d[:1] + struct.pack("<H", 3) + d[3:-4]), "format version 3"),
])
def test_a_damaged_micro_sd_log_is_refused_naming_the_byte(damage, message):
    data = open(USD, "rb").read()
    with pytest.raises(DcjaxError, match=f"byte [0-9]+: .*{message}"):
        _read_bytes(damage(data))


def test_a_micro_sd_log_becomes_a_flight_log_in_si_units_without_pose_or_battery():
    log = load_log(USD, "crazyflie_usd")
    raw = read_usd(USD)
    np.testing.assert_allclose(log.gyro_b[:, 1], raw.values["gyro.y"] * np.pi / 180.0)
    np.testing.assert_allclose(log.acc_b[:, 2], raw.values["acc.z"] * GRAVITY)
    assert np.median(log.acc_b[:, 2]) == pytest.approx(GRAVITY, rel=0.15)   # in flight
    assert log.t[0] == 0.0 and log.missing() == ("vbat", "quat", "pos")
    assert log.flight == (0, 3000)


def test_without_a_pose_a_motor_at_zero_in_flight_does_not_end_the_flight(tmp_path):
    """An excitation drives single motors to 0 in flight: with no height to gate on, the
    flight segment is where any motor is commanded."""
    data = bytearray(open(USD, "rb").read()[:-4])
    m1 = HEADER_BYTES + 2 + 8 + 6 * 4                 # motor.m1 in a record
    for k in range(1000, 1010):
        struct.pack_into("<I", data, m1 + k * RECORD.size, 0)
    path = tmp_path / "zero_m1"
    path.write_bytes(_with_crc(bytes(data)))
    log = load_log(str(path), "crazyflie_usd")
    assert np.sum(log.motors[:, 0] == 0) == 10 and log.flight == (0, 3000)


@pytest.mark.parametrize("rows, flight", [
    (range(1000, 1200), (0, 3000)),        # a 0.2 s cut of all four motors: still in flight
    (range(1000, 1600), (1600, 3000)),     # 0.6 s: a landing, the longer side is the flight
])
def test_without_a_pose_a_short_cut_of_every_motor_is_bridged_a_long_one_is_not(tmp_path, rows,
                                                                                 flight):
    data = bytearray(open(USD, "rb").read()[:-4])
    m1 = HEADER_BYTES + 2 + 8 + 6 * 4
    for k in rows:
        for j in range(4):
            struct.pack_into("<I", data, m1 + 4 * j + k * RECORD.size, 0)
    path = tmp_path / "cut"
    path.write_bytes(_with_crc(bytes(data)))
    log = load_log(str(path), "crazyflie_usd")
    assert np.all(log.motors[list(rows)] == 0)
    assert log.flight == flight


def test_an_unknown_variable_in_the_map_is_refused_with_what_the_log_has():
    with pytest.raises(DcjaxError, match=r"no variable\(s\) \['pm.vbatt'\] for vbat; it logs "
                                         r"\['acc.x'"):
        load_log(USD, "crazyflie_usd", columns={"vbat": ["pm.vbatt"]})


def test_log_info_lists_the_ten_channels_at_1_khz_with_units(capsys):
    assert main(["log", "info", USD]) == 0
    out = capsys.readouterr().out
    assert out.startswith(f"{USD}: crazyflie_usd, 3.0 s, 10 channels")
    rows = [line.split() for line in out.splitlines()[2:12]]
    assert [r[0] for r in rows] == ["acc.x", "acc.y", "acc.z", "gyro.x", "gyro.y", "gyro.z",
                                    "motor.m1", "motor.m2", "motor.m3", "motor.m4"]
    assert {r[1] for r in rows[:3]} == {"g"} and {r[1] for r in rows[3:6]} == {"deg/s"}
    for line in out.splitlines()[2:12]:
        rate = float(line.split()[-3])
        assert 990 < rate < 1020, line
    assert "no battery voltage" in out and "identify can fit" in out


def test_log_info_lists_a_ulogs_topics_and_rates():
    pytest.importorskip("pyulog", reason="PX4 ULog is the optional [logs] extra")
    info = loginfo.log_info(ULOG)
    rates = {c.name: c.rate_hz for c in info.channels}
    assert info.format == "px4_ulog"
    assert rates["sensor_combined"] == pytest.approx(200, rel=0.05)
    assert rates["actuator_outputs"] == pytest.approx(10, rel=0.05)
    assert any("identify refuses it" in s and "SDLOG_PROFILE" in s for s in info.identify)


def test_identify_on_a_slow_ulog_fails_with_the_rates_found(tmp_path, capsys):
    pytest.importorskip("pyulog", reason="PX4 ULog is the optional [logs] extra")
    cfg = tmp_path / "px4.toml"
    cfg.write_text(f'format = "px4_ulog"\n[logs]\ntrain = ["{ULOG}"]\n')
    assert main(["identify", str(cfg), "--out", str(tmp_path / "out"), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("dcjax: error: "), err
    rate = float(re.search(r"actuator_outputs at ([0-9.]+) Hz", err[0]).group(1))
    assert 9.0 < rate < 11.0, err
    assert "SDLOG_PROFILE" in err[0] and "100 Hz" in err[0]


def test_a_ulog_without_motor_topics_is_refused(monkeypatch):
    import dcjax.sysid.ulog as ulog

    t = np.linspace(0.0, 1.0, 500)
    monkeypatch.setattr(ulog, "read_ulog", lambda path: (1.0, {
        "sensor_combined": (t, {f"gyro_rad[{i}]": t * 0 for i in range(3)})}))
    with pytest.raises(DcjaxError, match="no actuator_motors or actuator_outputs topic"):
        load_log("x.ulg", "px4_ulog")


def test_without_pyulog_the_error_names_the_extra(monkeypatch):
    import builtins

    real = builtins.__import__

    def no_pyulog(name, *args, **kwargs):
        if name == "pyulog":
            raise ImportError("no pyulog")
        return real(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_pyulog)
    with pytest.raises(DcjaxError, match=r"needs pyulog: pip install -e '\.\[logs\]'"):
        load_log(ULOG, "px4_ulog")


def test_identify_fits_a_log_of_imu_and_motors_alone_and_says_what_it_lacks(tmp_path):
    spec = parse_identify({"name": "usd", "format": "crazyflie_usd", "logs": {"train": [USD]},
                           "model": {"skip": 0.0, "gyro_lowpass_hz": 80.0,
                                     "acc_lowpass_hz": 30.0},
                           "fit": {"steps": 5, "grid": {"mixer_delay": [0.0, 0.01],
                                                        "motor_time_constant": [0.04, 0.08]}}})
    result = identify(spec, None, progress=False)
    assert set(result["estimates"]) == {"mixer_delay", "motor_gain", "motor_time_constant",
                                        "thrust_scale"}
    assert all(np.isfinite(v) for v in result["train_nrmse"].values())
    notes = " ".join(result["notes"])
    assert "crazyflie_usd_log10_excerpt has no battery voltage and no attitude and no " \
           "position" in notes and "without voltage compensation" in notes
    with pytest.raises(DcjaxError, match="flapping_moment cannot be fitted .* the log has no "
                                         "attitude and no position; drop flapping_moment"):
        identify(parse_identify({**spec.raw, "free": ["mixer_delay", "flapping_moment"]}),
                 None, progress=False)
