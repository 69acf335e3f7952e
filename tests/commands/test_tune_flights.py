"""`dcjax tune` through replayed flights: synthetic flights (crazyflie_pid flown on the preset
and logged), the objective equal to the replay's prediction, forward-mode gradients against
central differences, a known optimum found, the outputs, and bad input refused."""

import json
import tomllib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import dcjax
from dcjax.commands import tune_flights as tf
from dcjax.sysid import flight_tune as ft
from dcjax.sysid.replay import sim_config
from dcjax.commands.cli import main
from dcjax.commands.replay import parse_gains
from synthetic_flights import circle_setpoints, fly_and_log, track


@pytest.fixture(scope="module")
def flights(tmp_path_factory):
    """Two 6 s circles flown by crazyflie_pid at its defaults on the preset and logged: one
    trained on (r = 0.5 m, 4 s a turn), one held out (r = 0.4 m, 5 s); their replay config."""
    folder = tmp_path_factory.mktemp("tune_flights")
    logs = []
    for name, radius, period in (("syn_train", 0.5, 4.0), ("syn_test", 0.4, 5.0)):
        sp = circle_setpoints(n=600, radius=radius, period=period)
        log, plant, _ = fly_and_log(track(sp, sp[0]), folder, name)
        logs.append(log)
    (folder / "replay.toml").write_text(
        f'vehicle = "{plant}"\ncontroller = "crazyflie_pid"\n'
        f'[logs]\nflights = ["{logs[0]}", "{logs[1]}"]\n')
    return folder


def _config(folder, free, margin="mixer_delay = 0.005\ngrowth = 2.0\ngrid = [0.0, 0.005]",
            extra="", name="tune.toml"):
    cfg = folder / name
    cfg.write_text(f'replay = "replay.toml"\ntrain = ["syn_train"]\n{extra}\n[free]\n{free}\n'
                   f'[margin]\n{margin}\n')
    return cfg


KP = '"posCtlPid.xKp" = [1.0, 12.0]\n"posCtlPid.yKp" = "posCtlPid.xKp"'
LEADS = '"delayComp.posLead" = [0.0, 0.1]\n"delayComp.mixLead" = [0.0, 0.05]'


def _programs(spec):
    """The tune's batch over the training flights and its loss, as tune_vehicle builds them."""
    flights = ft.tune_flights(spec)
    plants = ft.plants_of(spec.replay)
    train = [f for f in flights if f.split == "train"]
    config = sim_config([p for _, p in plants]
                        + [ft.with_mixer_delay(p, float(spec.grid[-1])) for _, p in plants],
                        max(float(f.t[-1]) for f in flights))
    data = ft.batch_args(ft.make_batch(train, plants, spec.floor_s, config))
    return flights, plants, config, data


def test_at_the_flown_gains_the_objective_is_the_replays_predicted_rmse(flights):
    """Nothing changes by default: at the flown gains and zero leads the tune's objective, and
    its per-flight score, equal `dcjax replay`'s predicted RMSE (float64 rounding)."""
    replayed = {r["log"]: r["predicted_rmse_m"] for r in
                dcjax.replay(str(flights / "replay.toml")).data["flights"]}
    with jax.enable_x64(True):
        spec = tf.load_flight_tune(str(_config(flights, f"{KP}\n{LEADS}")))
        tuned_flights, plants, config, data = _programs(spec)
        theta = ft.encode({"posCtlPid.xKp": 2.0, "delayComp.posLead": 0.0,
                           "delayComp.mixLead": 0.0}, spec)
        _, (objective, _) = jax.jit(ft.make_loss(spec, config))(jnp.asarray(theta), 1.0, *data)
        scores = ft.score(tuned_flights, plants, {}, spec.grid, spec.growth, config)
    np.testing.assert_allclose(float(objective), replayed["syn_train"], rtol=1e-12)
    for log, rmse in replayed.items():
        (score,) = scores[log].values()
        np.testing.assert_allclose(score["rmse_m"], rmse, rtol=1e-12)


def test_forward_mode_gradients_match_central_differences(flights):
    """∂loss/∂θ of each free parameter (a gain, both leads) within 1 % of central differences,
    with the margin penalty active (a floor the start does not meet), so the what-if
    rollouts' derivatives are checked too."""
    with jax.enable_x64(True):
        spec = tf.load_flight_tune(str(_config(
            flights, f"{KP}\n{LEADS}", margin="mixer_delay = 0.02\ngrowth = 1.001\n"
                                              "grid = [0.0, 0.02]")))
        _, _, config, data = _programs(spec)
        loss = ft.make_loss(spec, config)
        theta = jnp.asarray([0.2, 0.15, 0.1])
        value, (objective, worst), grad = jax.jit(ft.value_and_grad(loss))(theta, 0.3, *data)
        at = jax.jit(lambda th: loss(th, 0.3, *data)[0])
        # a step small enough to resolve the growth ratio: near the margin it is rough on the
        # scale of 1e-4 in θ (docs/tune.md), and float64 differences stay clean at 1e-8
        h = 1e-8
        for k in range(3):
            e = jnp.zeros(3).at[k].set(h)
            fd = (float(at(theta + e)) - float(at(theta - e))) / (2 * h)
            assert abs(float(grad[k]) - fd) <= 0.01 * abs(fd), (k, float(grad[k]), fd)
    assert float(worst) > spec.growth and float(value) > float(objective)   # penalty active


def test_the_tune_finds_a_known_optimum_and_writes_its_outputs(flights, tmp_path):
    """The position gain that tracks the training circle best, found by flying a grid of it
    (an interior minimum of the flown RMSE), is the one the tune finds; tune.json, gains.toml
    (which replay reads), set_parameters.py, tune.md and front.png are written."""
    cfg = _config(flights, KP, extra="[optimizer]\niterations = 25\nlearning_rate = 0.05",
                  margin="mixer_delay = 0.005\ngrowth = 2.0\ngrid = [0.0, 0.005]\n"
                         "front = [0.0025]")
    with jax.enable_x64(True):
        spec = tf.load_flight_tune(str(cfg))
        tuned_flights, plants, config, _ = _programs(spec)
        train = [f for f in tuned_flights if f.split == "train"]
        grid = np.arange(2.0, 8.01, 0.25)
        rmse = [next(iter(ft.score(train, plants, {"posCtlPid.xKp": kp, "posCtlPid.yKp": kp},
                                   spec.grid, spec.growth, config)["syn_train"].values()))
                ["rmse_m"] for kp in grid]
    best = int(np.argmin(rmse))
    assert 0 < best < len(grid) - 1, rmse                       # inside the bounds
    out = tmp_path / "out"
    assert main(["tune", str(cfg), "--out", str(out), "--no-progress"]) == 0
    result = json.loads((out / "tune.json").read_text())
    kp = result["gains"]["posCtlPid.xKp"]
    assert abs(kp - grid[best]) <= 0.25, (kp, grid[best], rmse)
    assert result["gains"]["posCtlPid.yKp"] == kp               # shared
    assert result["train"]["rmse_tuned_m"] <= min(rmse) * 1.02      # default: 1.8x min
    (train_record,) = [r for r in result["flights"] if r["split"] == "train"]
    assert train_record["rmse_default_m"] > train_record["rmse_tuned_m"]
    assert {"log", "split", "rmse_default_m", "rmse_tuned_m", "margin_default_s",
            "margin_tuned_s", "plants"} <= set(train_record)
    with jax.enable_x64(True):
        gains, _ = parse_gains(str(out / "gains.toml"), str(out))
    assert float(gains["crazyflie_pid"].pos_kp[0]) == pytest.approx(kp, rel=1e-12)
    assert tomllib.loads((out / "gains.toml").read_text())["posCtlPid"]["yKp"] == kp
    assert f'param.set_value("posCtlPid.xKp", "{kp:.6g}")' in (
        out / "set_parameters.py").read_text()
    assert [p["floor_s"] for p in result["front"]] == [0.0025, 0.005]
    assert (out / "front.png").stat().st_size > 0 and "syn_test" in (out / "tune.md").read_text()


def test_the_mellinger_controller_tunes_by_its_own_names(tmp_path):
    """A Mellinger flight's ctrlMel gains and mixer lead: a tune runs on them, and the cflib
    lines select the Mellinger controller before setting its gains."""
    from dcjax.model.crazyflie_mellinger import crazyflie_mellinger

    sp = circle_setpoints(n=400, radius=0.4, period=4.0)
    log, plant, _ = fly_and_log(track(sp, sp[0]), tmp_path, "syn_mel", crazyflie_mellinger)
    (tmp_path / "replay.toml").write_text(
        f'vehicle = "{plant}"\ncontroller = "crazyflie_mellinger"\n[logs]\nflights = ["{log}"]\n')
    cfg = tmp_path / "tune.toml"
    cfg.write_text('replay = "replay.toml"\ncontroller = "crazyflie_mellinger"\n'
                   'train = ["syn_mel"]\n[free]\n"ctrlMel.kp_xy" = [0.2, 1.0]\n'
                   '"delayComp.mixLead" = [0.0, 0.02]\n[margin]\nmixer_delay = 0.005\n'
                   'growth = 2.0\ngrid = [0.0, 0.005]\n[optimizer]\niterations = 3\n')
    result = dcjax.tune(str(cfg))
    assert result.controller == "crazyflie_mellinger"
    assert result.train["rmse_tuned_m"] < result.train["rmse_default_m"]
    result.write(str(tmp_path / "out"))
    lines = (tmp_path / "out" / "set_parameters.py").read_text()
    assert lines.index('"stabilizer.controller", "2"') < lines.index('"ctrlMel.kp_xy"')
    assert "# delayComp.mixLead" in lines


@pytest.mark.parametrize("free, margin, message", [
    ('"posCtlPid.xkp" = [1.0, 4.0]', None, "did you mean 'posCtlPid.xKp'"),
    ('"posCtlPid.xKp" = [-1.0, 4.0]', None, "must be >= 0"),
    ('"delayComp.mixLead" = [0.0, 0.8]', None, r"within \[0, 0.5\]"),
    ('"posCtlPid.xKp" = [3.0, 4.0]', None, "must contain the flown value 2"),
    ('"posCtlPid.yKp" = "posCtlPid.zKp"', None, "must name a free parameter"),
    ('"vbat" = [3.0, 4.0]', None, "the vehicle's, not a gain"),
    ('"posCtlPid.xKp" = [1.0, 4.0]', "mixer_delay = 0.3", r"mixer_delay must lie in \(0, 0.2\]"),
    ('"posCtlPid.xKp" = [1.0, 4.0]', "growth = 1.0", r"growth must lie in \(1, 3\]"),
])
def test_bad_tune_configs_get_one_error_line(flights, capsys, free, margin, message):
    cfg = _config(flights, free, margin=margin or "mixer_delay = 0.01", name="bad.toml")
    assert main(["tune", str(cfg), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("dcjax: error:"), err
    assert __import__("re").search(message, err[0]), err[0]


def test_a_margin_floor_no_gains_meet_names_the_best_margin_found(flights, capsys):
    """RMSE growth at most 1 % at +0.2 s of Δ_η: no position gain keeps it; one error line
    naming the best margin found."""
    cfg = _config(flights, KP, extra="[optimizer]\niterations = 2",
                  margin="mixer_delay = 0.2\ngrowth = 1.01\ngrid = [0.0, 0.01, 0.2]",
                  name="unmeetable.toml")
    assert main(["tune", str(cfg), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("dcjax: error: margin floor not met"), err
    assert "the best margin found" in err[0] and "ms" in err[0], err[0]
