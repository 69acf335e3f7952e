"""`dcjax replay`: a synthetic round trip (crazyflie_pid flown on a known plant, written as a
NanoBench log, replayed) and bad input refused with one error line."""

import csv
import json
import re

import jax.numpy as jnp
import numpy as np
import pytest

from dcjax.commands.cli import main
from dcjax.commands.replay import parse_replay, replay
from dcjax.sysid.replay import best_lag
from dcjax.model.crazyflie_mellinger import crazyflie_mellinger
from dcjax.model.crazyflie_pid import crazyflie_pid
from synthetic_flights import circle_setpoints, fly_and_log, track

F64 = jnp.float64


@pytest.fixture(scope="module")
def flown(tmp_path_factory):
    """A 6 s slow circle (r = 0.5 m, 6 s period) from its start at rest, setpoints at 100 Hz,
    flown by crazyflie_pid on the preset at thrust to weight 2, and its NanoBench log."""
    sp = circle_setpoints()
    folder = tmp_path_factory.mktemp("replay")
    log, plant, trace = fly_and_log(track(sp, sp[0]), folder, "synthetic_circle")
    return folder, log, plant, trace


def _config(folder, log, plant, extra=""):
    cfg = folder / "replay.toml"
    cfg.write_text(f'vehicle = "{plant}"\ncontroller = "crazyflie_pid"\n{extra}\n'
                   f'[logs]\nflights = ["{log}"]\n')
    return cfg


def test_a_replayed_synthetic_flight_reproduces_itself(flown, tmp_path):
    """The replay flies the logged setpoint from the logged start with the same plant and
    gains: under 1 mm from the flight it replays, ratio 1.00 ± 0.01, the same lag, and the
    logged commands recomputed."""
    folder, log, plant, _ = flown
    cfg = _config(folder, log, plant)
    out = tmp_path / "out"
    assert main(["replay", str(cfg), "--out", str(out), "--no-progress"]) == 0
    result = json.loads((out / "replay.json").read_text())
    (record,) = result["flights"]
    assert record["excluded"] is None and record["diverged_at_s"] is None
    assert record["replay_error_m"] < 1e-3, record
    assert abs(record["ratio"] - 1.0) < 0.01, record
    assert abs(record["predicted_lag_s"] - record["measured_lag_s"]) <= 0.01
    assert 0.3 < record["measured_lag_s"] < 0.7          # the 1/kp lag of the position loop
    assert record["attitude_cmd_rmse_deg"] < 0.05 and record["pwm_nrmse"] < 0.01, record
    assert record["measured_rmse_m"] > 0.1               # the flight does lag its setpoint
    assert "provenance" in result and (out / "replay.md").read_text().count("|") > 20
    assert (out / "synthetic_circle.png").stat().st_size > 0


@pytest.fixture(scope="module")
def climbed(tmp_path_factory):
    """A flight that builds up position-loop memory before its circle: 2.5 s climbing from
    0.3 m to a 1 m setpoint, then a 5.5 s circle (5 s period); its trace, log and plant."""
    sp = circle_setpoints(n=800, period=5.0, start_s=2.5)
    folder = tmp_path_factory.mktemp("climbed")
    log, plant, trace = fly_and_log(track(sp, [0.5, 0.0, 0.3]), folder, "climbed")
    return folder, log, plant, trace, sp


def test_a_replay_from_mid_flight_starts_with_the_position_loops_memory(climbed, monkeypatch):
    """Re-flown from 3 s into the flight, the replay starts with the position integrals the
    flight had built up (the sum of the logged position error since the loop's reset, here at
    the first airborne row) and so follows it; started without them it does not."""
    from dcjax.sysid import replay as replay_module
    from dcjax.sysid.replaylog import load_replay_flight

    folder, log, plant, trace, sp = climbed
    spec = parse_replay({"vehicle": str(plant), "logs": {"flights": [
        {"path": str(log), "start": 3.5, "stop": 8.49}]}})
    (record,) = replay(spec, None, progress=False)["flights"]
    # the loop's 300 ticks over the 3 s before the start, each error in the body-yaw frame
    rows = np.arange(1, 300) * 10 - 1          # the trace row of the state at each tick after 0
    pos = np.concatenate([[[0.5, 0.0, 0.3]], np.asarray(trace.pos)[rows]])
    w, x, y, z = np.concatenate([[[1.0, 0.0, 0.0, 0.0]], np.asarray(trace.quat)[rows]]).T
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    err = sp[:300] - pos
    body = np.stack([np.cos(yaw) * err[:, 0] + np.sin(yaw) * err[:, 1],
                     -np.sin(yaw) * err[:, 0] + np.cos(yaw) * err[:, 1], err[:, 2]], -1)
    expected = np.sum(body, axis=0) * 0.01
    assert expected[2] > 0.1                   # the climb left memory behind
    np.testing.assert_allclose(record["start_memory"]["position_integral"], expected,
                               atol=1e-9)
    assert record["start_memory"]["attitude_cmd_rmse_deg"] < 1e-6
    assert record["replay_error_m"] < 0.01, record      # the other integrators start at hover

    forgetful = [dict(m, position_integral=[0.0, 0.0, 0.0])
                 for m in replay_module.start_memories(spec, "crazyflie_pid", [
                     load_replay_flight(str(log), "nanobench", 3.5, 8.49)])]
    monkeypatch.setattr(replay_module, "start_memories", lambda *_: forgetful)
    (without,) = replay(spec, None, progress=False)["flights"]
    assert without["replay_error_m"] > 4 * record["replay_error_m"], without


def test_the_position_loop_flies_on_the_logged_estimate(tmp_path):
    """A flight whose onboard estimate is 5 cm off in x and 0.1 m/s off in y (the loop flies on
    it, so the vehicle holds off its setpoint), logged with that estimate: replayed on the
    logged estimate it reproduces itself; replayed on the state itself it misses by the
    offset."""
    sp = circle_setpoints()
    error = np.tile([0.05, 0.0, 0.0, 0.0, 0.1, 0.0], (600, 1))
    log, plant, _ = fly_and_log(track(sp, sp[0], error), tmp_path, "estimated")
    raw = {"vehicle": str(plant), "logs": {"flights": [str(log)]}}
    (logged,) = replay(parse_replay(raw), None, progress=False)["flights"]
    (none,) = replay(parse_replay({**raw, "estimate": "none"}), None,
                     progress=False)["flights"]
    assert logged["replay_error_m"] < 1e-3, logged
    assert logged["attitude_cmd_rmse_deg"] < 0.05, logged
    assert none["replay_error_m"] > 0.03, none
    from dcjax.errors import DcjaxError
    with pytest.raises(DcjaxError, match=r"estimate must be one of \['logged', 'none'\]"):
        parse_replay({**raw, "estimate": "vicon"})


def test_the_best_lag_recovers_a_known_shift():
    t = np.arange(1000) * 0.01
    sp = np.stack([np.cos(t), np.sin(t), np.ones_like(t)], -1)
    pos = np.stack([np.cos(t - 0.37), np.sin(t - 0.37), np.ones_like(t)], -1)
    assert best_lag(t, sp, pos) == pytest.approx(0.37, abs=0.006)


def _rewrite(src, dst, change):
    with open(src, newline="") as f:
        rows = list(csv.DictReader(f))
    rows = change(rows)
    with open(dst, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)


def _drop_setpoints(rows):
    return [{k: v for k, v in r.items() if not k.startswith("sp_ctrltarget")} for r in rows]


def _grounded(rows):
    for r in rows:
        r["pz"] = "0.05"
    return rows


def _still(rows):
    for r in rows:
        r["sp_ctrltarget_x"], r["sp_ctrltarget_y"] = "0.5", "0.0"
    return rows


@pytest.mark.parametrize("change, message", [
    (_drop_setpoints, "lacks column.*sp_ctrltarget_x.*replay needs the setpoints"),
    (_grounded, "never leaves the ground"),
    (_still, "no segment where the setpoint moves in flight"),
])
def test_bad_logs_get_one_error_line(flown, tmp_path, capsys, change, message):
    folder, log, plant, _ = flown
    bad = tmp_path / "bad.csv"
    _rewrite(log, bad, change)
    cfg = _config(tmp_path, bad, plant)
    assert main(["replay", str(cfg), "--out", str(tmp_path / "out"), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("dcjax: error: "), err
    assert re.search(message, err[0]), err[0]


def _frozen(rows):
    """The controller log group at its pre-take-off values throughout, as under Mellinger."""
    for r in rows:
        r["pid_controller_roll"] = r["pid_controller_pitch"] = "0.0"
        r["pid_controller_cmd_thrust"] = "0.0"
    return rows


def test_a_log_the_controller_contradicts_is_excluded_in_a_batch_and_refused_alone(
        flown, tmp_path, capsys):
    """The controller is read from the log: a PID log updates its controller group in flight, a
    frozen group shows another controller. Replayed with the controller the log contradicts, a
    flight is excluded naming what the log shows (the others are re-flown, with one warning
    line); alone, the replay fails with one error line."""
    folder, log, plant, _ = flown
    frozen = tmp_path / "frozen.csv"
    _rewrite(log, frozen, _frozen)
    raw = {"vehicle": str(plant), "logs": {"flights": [str(frozen), str(log)]}}
    with pytest.warns(UserWarning, match="frozen: excluded: the log shows a controller other "
                                         "than the PID"):
        excluded, flown_record = replay(parse_replay(raw), None, progress=False)["flights"]
    assert excluded["logged_controller"] == "crazyflie_mellinger", excluded
    assert excluded["replay_error_m"] is None and excluded["start_memory"] is None
    assert flown_record["excluded"] is None and flown_record["replay_error_m"] < 1e-3
    assert flown_record["logged_controller"] == "crazyflie_pid"
    as_mellinger = parse_replay({**raw, "controller": "crazyflie_mellinger",
                                 "logs": {"flights": [str(log)]}})
    cfg = tmp_path / "mellinger.toml"
    cfg.write_text(f'vehicle = "{plant}"\ncontroller = "crazyflie_mellinger"\n'
                   f'[logs]\nflights = ["{log}"]\n')
    assert as_mellinger.flight_controllers == ("crazyflie_mellinger",)
    assert main(["replay", str(cfg), "--no-progress", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("dcjax: error: "), err
    assert "the log shows the PID cascade" in err[0] and "not crazyflie_mellinger" in err[0]


def test_an_unknown_gain_names_the_closest(flown, tmp_path, capsys):
    folder, log, plant, _ = flown
    cfg = _config(tmp_path, log, plant, '[gains]\n"posCtlPid.xKP" = 2.5')
    assert main(["replay", str(cfg), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "did you mean 'posCtlPid.xKp'" in err[0], err


def test_gains_tables_and_files_set_the_firmware_parameters(flown, tmp_path):
    folder, log, plant, _ = flown
    raw = {"vehicle": str(plant), "logs": {"flights": [str(log)]},
           "gains": {"posCtlPid": {"xKp": 2.5}, "pid_rate.yaw_ki": 20.0}}
    spec = parse_replay(raw)
    pid = spec.gains["crazyflie_pid"]
    assert np.asarray(pid.pos_kp).tolist() == [2.5, 2.0, 2.0]
    assert float(pid.rate_ki[2]) == 20.0
    spec = parse_replay({**raw, "gains": "configs/crazyflie_pid_gains.toml"})
    default = crazyflie_pid(F64)
    for name in ("pos_kp", "vel_ki", "att_kd", "rate_ilimit", "thrust_base"):
        np.testing.assert_allclose(np.asarray(getattr(spec.gains["crazyflie_pid"], name)),
                                   np.asarray(getattr(default, name)))
    # one table names either controller's parameters; each takes its own
    spec = parse_replay({**raw, "gains": {"ctrlMel": {"kp_xy": 0.5}, "posCtlPid.xKp": 2.5,
                                          "vbat": 3.8}})
    assert float(spec.gains["crazyflie_mellinger"].kp_xy) == 0.5
    assert float(spec.gains["crazyflie_pid"].pos_kp[0]) == 2.5
    assert float(spec.gains["crazyflie_mellinger"].vbat) == 3.8
    from dcjax.errors import DcjaxError
    with pytest.raises(DcjaxError, match="did you mean 'ctrlMel.kp_xy'"):
        parse_replay({**raw, "gains": {"ctrlMel.kp_xyz": 1.0}})


def test_a_log_of_another_format_is_refused():
    from dcjax.errors import DcjaxError
    from dcjax.sysid.replaylog import load_replay_flight

    with pytest.raises(DcjaxError, match="no setpoint channels"):
        load_replay_flight("log10", "crazyflie_usd")


def test_replay_runs_the_api_without_writing(flown):
    folder, log, plant, _ = flown
    spec = parse_replay({"vehicle": str(plant), "logs": {"flights": [str(log)]}})
    result = replay(spec, None, progress=False)
    assert result["flights"][0]["replay_error_m"] < 1e-3


def test_whatif_reflies_each_flight_at_every_point(flown):
    """The unchanged plant and an added 0 ms give the same RMSE (the same rollout), and the
    closed-loop RMSE over the segment equals the record's own to 1 % (1 kHz against 100 Hz
    samples); an unknown axis is refused naming the allowed ones."""
    folder, log, plant, _ = flown
    spec = parse_replay({"vehicle": str(plant), "logs": {"flights": [str(log)]},
                         "whatif": {"mixer_delay": [0.0, 0.03], "delay_scale": [1.0, 2.0]}})
    (record,) = replay(spec, None, progress=False)["flights"]
    w = record["whatif"]
    md = w["axes"]["mixer_delay"]
    assert md["rmse_m"][0] == pytest.approx(w["unchanged_rmse_m"], rel=1e-12)
    assert w["axes"]["delay_scale"]["rmse_m"][0] == pytest.approx(w["unchanged_rmse_m"],
                                                                  rel=1e-12)
    assert w["unchanged_rmse_m"] == pytest.approx(record["predicted_rmse_m"], rel=0.01)
    assert md["diverged"][1] or md["rmse_m"][1] != md["rmse_m"][0]
    from dcjax.errors import DcjaxError
    with pytest.raises(DcjaxError, match="unknown key.*position_lag|position_lag.*allowed"):
        parse_replay({"vehicle": str(plant), "logs": {"flights": [str(log)]},
                      "whatif": {"position_lag": [0.0]}})
    with pytest.raises(DcjaxError, match="whatif.mixer_delay must be >= 0"):
        parse_replay({"vehicle": str(plant), "logs": {"flights": [str(log)]},
                      "whatif": {"mixer_delay": [-0.01]}})


def test_a_replay_over_the_memory_limit_is_refused_before_flying(flown, tmp_path, capsys):
    folder, log, plant, _ = flown
    cfg = _config(tmp_path, log, plant)
    assert main(["--max-memory-gb", "0.001", "replay", str(cfg), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "makes 1 rollouts, an estimated" in err[0], err
    assert "--max-memory-gb" in err[0]


@pytest.fixture(scope="module")
def mellinger_flown(tmp_path_factory):
    """A trefoil-like path (a 0.5 m circle, 7 s period, whose height swings ±0.15 m twice a
    turn) flown by crazyflie_mellinger from rest, and its NanoBench log."""
    sp = circle_setpoints(n=700, period=7.0)
    phase = np.arange(700) * 0.01 * 2.0 * np.pi / 7.0
    sp[:, 2] = 1.0 + 0.15 * np.sin(2.0 * phase)
    folder = tmp_path_factory.mktemp("mellinger")
    log, plant, trace = fly_and_log(track(sp, sp[0]), folder, "mellinger_trefoil",
                                     crazyflie_mellinger)
    return folder, log, plant, trace


def test_a_replayed_synthetic_mellinger_flight_reproduces_itself(mellinger_flown):
    """Read from the log (its controller group frozen), the flight is re-flown by
    crazyflie_mellinger over its whole moving part, climbs and dips included: under 1 mm from
    the flight, ratio 1.00 ± 0.01, the same z offset; the commands it did not log are null,
    saying why."""
    folder, log, plant, _ = mellinger_flown
    spec = parse_replay({"vehicle": str(plant), "controller": "from_log",
                         "logs": {"flights": [str(log)]}})
    (record,) = replay(spec, None, progress=False)["flights"]
    assert record["controller"] == record["logged_controller"] == "crazyflie_mellinger"
    assert record["diverged_at_s"] is None
    assert record["segment_s"][1] - record["segment_s"][0] > 6.5, record["segment_s"]
    assert record["replay_error_m"] < 1e-3, record
    assert abs(record["ratio"] - 1.0) < 0.01, record
    assert record["predicted_z_offset_m"] == pytest.approx(record["measured_z_offset_m"],
                                                           abs=1e-3)
    assert record["attitude_cmd_rmse_deg"] is None and record["thrust_cmd_nrmse"] is None
    assert "not in the log" in record["commands_not_logged"]
    assert record["start_memory"]["commands_not_logged"]


def test_the_feedforward_whatif_feeds_the_mellinger_and_not_the_pid(flown, mellinger_flown):
    """whatif.feedforward: the Mellinger flight re-flown with its setpoint's velocity and
    acceleration tracks closer than without (its controller uses them), the share it accounts
    for is 1 − with/without; the PID flight's is null, saying its position mode ignores them."""
    from dcjax.errors import DcjaxError

    spec = parse_replay({"vehicle": str(mellinger_flown[2]), "controller": "from_log",
                         "logs": {"flights": [str(flown[1]), str(mellinger_flown[1])]},
                         "whatif": {"feedforward": True}})
    pid, mel = replay(spec, None, progress=False)["flights"]
    assert pid["feedforward"]["rmse_m"] is None and "ignores" in pid["feedforward"]["note"]
    ff = mel["feedforward"]
    assert ff["rmse_m"] < 0.6 * mel["predicted_rmse_m"], (ff, mel["predicted_rmse_m"])
    assert ff["accounts_for"] == pytest.approx(1.0 - ff["rmse_m"] / mel["predicted_rmse_m"])
    with pytest.raises(DcjaxError, match="whatif.feedforward must be true or false"):
        parse_replay({"logs": {"flights": [str(flown[1])]}, "whatif": {"feedforward": 1}})


def test_log_info_names_the_controller_a_log_shows(flown, mellinger_flown):
    from dcjax.sysid.loginfo import format_info, log_info

    pid = format_info(log_info(str(flown[1])))
    mellinger = format_info(log_info(str(mellinger_flown[1])))
    assert "flown by the PID cascade" in pid and 'controller = "crazyflie_pid"' in pid
    assert "a controller other than the PID" in mellinger
    assert 'controller = "crazyflie_mellinger"' in mellinger


def test_an_onboard_dropout_is_found_and_no_row_past_it_is_read(flown, tmp_path):
    """The onboard columns of the synthetic PID flight from 4.5 s on replaced by their linear
    extrapolation, as an aligner fills a dropout (motors past 65535, setpoints running away):
    identify's reader keeps the rows before it, the replay's segment ends before it and says
    where, and the replay still reproduces the flight."""
    from dcjax.sysid.flightlog import load_log

    folder, log, plant, _ = flown
    onboard = [c for c in csv.DictReader(open(log)).fieldnames if c.startswith(
        ("imu_", "motor_", "est_", "att_", "sp_", "pid_"))]
    bad = tmp_path / "dropout.csv"

    def extrapolated(rows):
        t = np.array([float(r["t"]) for r in rows])
        cut = int(np.searchsorted(t, 4.5))
        for c in onboard:
            x = np.array([float(r[c]) for r in rows])
            slope = (x[cut - 1] - x[cut - 2]) / (t[cut - 1] - t[cut - 2])
            slope += 3e4 if c.startswith("motor_") else 0.0       # the motors run past 65535
            for k in range(cut, len(rows)):
                rows[k][c] = repr(float(x[cut - 1] + slope * (t[k] - t[cut - 1])))
        return rows

    _rewrite(log, bad, extrapolated)
    read = load_log(str(bad))
    assert 4.45 <= read.dropout_s < 4.5              # the last logged row starts the line
    assert read.t[-1] < read.dropout_s and np.all(read.motors <= 65535)
    spec = parse_replay({"vehicle": str(plant), "logs": {"flights": [str(bad)]}})
    (record,) = replay(spec, None, progress=False)["flights"]
    assert record["dropout_s"] == pytest.approx(read.dropout_s)
    assert record["segment_s"][1] < record["dropout_s"]
    assert record["replay_error_m"] < 1e-3, record


def test_candidate_plants_are_checked_against_every_flight(flown, tmp_path):
    """The true plant and one with 80 ms more dead time each re-fly the flight: the true one
    agrees on all four checks and ranks first, the other does not; the margins' spread is over
    the agreeing plant alone."""
    folder, log, plant, _ = flown
    slow = tmp_path / "slow_plant.toml"
    slow.write_text(plant.read_text().replace("mixer_delay = 0.002", "mixer_delay = 0.082"))
    assert "mixer_delay = 0.082" in slow.read_text()
    spec = parse_replay({"vehicle": str(plant), "plants": [str(slow)],
                         "logs": {"flights": [str(log)]}, "whatif": {"mixer_delay": [0.0, 0.1]}})
    result = replay(spec, tmp_path / "out", progress=False)
    (record,) = result["flights"]
    assert record["plants"][str(plant)]["agreement"]["agrees"]
    assert not record["plants"][str(slow)]["agreement"]["agrees"], record["plants"]
    assert result["plants"][str(plant)]["rank"] == 1
    assert result["plants"][str(plant)]["agrees_with_all"]
    assert record["margin_spread"]["plants"] == [str(plant)]
    grows = record["whatif"]["axes"]["mixer_delay"]["grows_10pct_at"]
    spread = record["margin_spread"]["mixer_delay"]["grows_10pct_at"]
    assert spread["min"] == grows and spread["off_grid"] == (grows is None)
    assert "## Plants" in (tmp_path / "out" / "replay.md").read_text()


def test_replay_as_a_python_function_returns_data_and_writes_only_when_asked(flown, tmp_path):
    import dcjax

    folder, log, plant, _ = flown
    result = dcjax.replay({"vehicle": str(plant), "logs": {"flights": [str(log)]}})
    assert result.flights[0].replay_error_m < 1e-3 and result.flights[0].controller == (
        "crazyflie_pid")
    assert not (tmp_path / "out").exists()
    result.write(str(tmp_path / "out"))
    written = json.loads((tmp_path / "out" / "replay.json").read_text())
    assert written["flights"][0]["ratio"] == pytest.approx(result.flights[0].ratio)
    assert (tmp_path / "out" / "synthetic_circle.png").stat().st_size > 0
