"""`dcjax identify`: a vehicle's actuation delay, motor lag and thrust scale from its flight logs.

The config is read here (keys: docs/identify.md); the fit is `dcjax.sysid.fit` and the model
`dcjax.sysid.shooting` (docs/model.md §8). Outputs: identify.json (estimates, spread, scores,
notes on this fit), plant.toml (the base vehicle with the identified values) and three plots.
`--evaluate PLANT.toml` scores a vehicle on the config's logs without fitting.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from dcjax.commands.config import (
    parse_grid_axis,
    parse_int,
    parse_log_entries,
    parse_name,
    parse_vehicle,
)
from dcjax.commands.outputs import (
    Progress,
    atomic_write,
    config_name,
    provenance,
    read_toml,
    replaced_folder,
    writable_folder,
)
from dcjax.commands.vehicle_file import vehicle_toml
from dcjax.errors import DcjaxError, check_keys, check_number, show
from dcjax.sim.clock import check_precision
from dcjax.sysid import shooting
from dcjax.sysid.fit import (
    FREE,
    LOSSES,
    MODES,
    RMSE_UNITS,
    UNITS,
    Fit,
    IdentifySpec,
    drag_estimate,
    estimates,
    fit_logs,
    fmt_estimate,
    hold_nrmse,
    logs_and_norm,
    make_programs,
    plant_vehicle,
    read_logs,
    read_logs_noting_gaps,
    scale_of_plant,
    score_logs,
    spread,
    unpack,
)
from dcjax.sysid.flightlog import BINARY_FORMATS, FORMATS

TOP_KEYS = {"name", "vehicle", "format", "columns", "acc_unit", "motor_order", "free", "logs",
            "model", "fit"}
MODEL_KEYS = {"window", "stride", "dt", "min_altitude", "skip", "command_hold", "command_map",
              "vbat_ref", "max_delay", "gyro_lowpass_hz", "acc_lowpass_hz"}
FIT_KEYS = {"steps", "learning_rate", "mode", "loss", "grid"}
def parse_identify(raw: dict, name: str = "identify", config_dir: str = ".") -> IdentifySpec:
    """An identify config (the shared vocabulary plus [logs], [model], [fit]); DcjaxError on
    anything unknown or out of range, naming the key and the value."""
    check_keys("identify config", raw, TOP_KEYS)
    label, vehicle = parse_vehicle("vehicle", raw.get("vehicle", "crazyflie"), config_dir,
                                   dtype=jnp.float64)
    columns = raw.get("columns")
    fmt = raw.get("format", "nanobench" if columns is None else "columns")
    known = sorted(FORMATS) + list(BINARY_FORMATS)
    if fmt not in known and not (fmt == "columns" and columns is not None):
        raise DcjaxError(f"format must be one of {known} (or give a [columns] table for a CSV "
                         f"log), got {show(fmt)}")
    if columns is not None and not isinstance(columns, dict):
        raise DcjaxError(f"[columns] must be a table of model key → column name(s), got {show(columns)}")
    order = raw.get("motor_order", list(shooting.NANOBENCH_MOTOR_ORDER))
    if not isinstance(order, list) or sorted(order) != [1, 2, 3, 4]:
        raise DcjaxError(f"motor_order must list the log's motor columns 1-4 in dcjax rotor order "
                         f"(front-left, back-left, back-right, front-right), got {show(order)}")
    free = raw.get("free", ["mixer_delay", "motor_gain", "thrust_scale"])
    if not isinstance(free, list) or not free or any(f not in FREE for f in free) \
            or len(set(free)) != len(free):
        raise DcjaxError(f"free must be a non-empty list of distinct names from {list(FREE)}, "
                         f"got {show(free)}")
    logs = raw.get("logs")
    if not isinstance(logs, dict) or "train" not in logs:
        raise DcjaxError("identify config needs a [logs] table with train = [...] (and "
                         "optionally test = [...])")
    check_keys("[logs]", logs, {"train", "test"})
    train = parse_log_entries("logs.train", logs["train"], config_dir)
    test = parse_log_entries("logs.test", logs.get("test", []), config_dir)
    if not train:
        raise DcjaxError("logs.train is empty: the fit needs at least one log")
    model = raw.get("model", {})
    check_keys("[model]", model, MODEL_KEYS)
    num = lambda table, key, default, where: (check_number(f"{where}.{key}", table[key],  # noqa: E731
                                                           positive=True)
                                              if key in table else default)
    windows = shooting.WindowSpec(window=num(model, "window", 0.05, "model"),
                               stride=num(model, "stride", 0.05, "model"),
                               dt=num(model, "dt", 1e-3, "model"),
                               min_altitude=num(model, "min_altitude", 0.2, "model"),
                               skip=check_number("model.skip", model.get("skip", 1.0)),
                               command_hold=num(model, "command_hold",
                                                1.0 / float(vehicle.mixer_hz), "model"),
                               gyro_lowpass_hz=check_number(
                                   "model.gyro_lowpass_hz", model.get("gyro_lowpass_hz", 0.0)),
                               acc_lowpass_hz=check_number(
                                   "model.acc_lowpass_hz", model.get("acc_lowpass_hz", 0.0)))
    for key in ("gyro_lowpass_hz", "acc_lowpass_hz"):
        value = getattr(windows, key)
        if value < 0 or value >= 0.5 / windows.dt:
            raise DcjaxError(f"model.{key} must be 0 (no filter) or a cut-off in (0, "
                             f"{0.5 / windows.dt:g}) Hz below the physics grid's Nyquist "
                             f"frequency, got {show(value)}")
    if windows.window < 2 * windows.dt:
        raise DcjaxError(f"model.window ({windows.window:g} s) must span at least two physics "
                         f"steps (dt = {windows.dt:g} s)")
    cmap_name = model.get("command_map", "forster2015")
    if cmap_name not in shooting.COMMAND_MAPS:
        raise DcjaxError(f"model.command_map must be one of {sorted(shooting.COMMAND_MAPS)}, got "
                         f"{show(cmap_name)}")
    vbat_ref = model.get("vbat_ref", shooting.DEFAULT_VBAT_REF)
    if vbat_ref is not False:
        vbat_ref = check_number("model.vbat_ref", vbat_ref, positive=True)
    entry = shooting.COMMAND_MAPS[cmap_name]
    cmap = shooting.CommandMap(entry["coefficients"], vbat_ref or None, entry["full_scale"])
    max_delay = num(model, "max_delay", 0.05, "model")
    fit = raw.get("fit", {})
    check_keys("[fit]", fit, FIT_KEYS)
    mode = fit.get("mode", "reverse")
    if mode not in MODES:
        raise DcjaxError(f"fit.mode must be one of {list(MODES)}, got {show(mode)}")
    loss = fit.get("loss", "likelihood")
    if loss not in LOSSES:
        raise DcjaxError(f"fit.loss must be one of {list(LOSSES)}, got {show(loss)}")
    grid = fit.get("grid", {})
    check_keys("fit.grid", grid, {"mixer_delay", "motor_time_constant"})
    grid_delay = parse_grid_axis("fit.grid.mixer_delay", grid.get(
        "mixer_delay", {"start": 0.0, "stop": 0.04, "num": 21}))
    grid_tau = parse_grid_axis("fit.grid.motor_time_constant", grid.get(
        "motor_time_constant", {"start": 0.01, "stop": 0.2, "num": 16, "log": True}))
    if np.any(grid_delay < 0) or np.any(grid_delay > max_delay):
        raise DcjaxError(f"fit.grid.mixer_delay must lie in [0, model.max_delay = {max_delay:g}] s")
    if np.any(grid_tau <= 0):
        raise DcjaxError("fit.grid.motor_time_constant must be > 0 s")
    return IdentifySpec(
        name=parse_name(raw, name), vehicle_label=label, vehicle=vehicle, fmt=fmt,
        columns=columns, acc_unit=raw.get("acc_unit"), motor_order=tuple(order), free=tuple(free),
        train=train, test=test, windows=windows, cmap=cmap, command_map=cmap_name,
        max_delay=max_delay, steps=parse_int("fit.steps", fit.get("steps", 300), minimum=0),
        learning_rate=check_number("fit.learning_rate", fit.get("learning_rate", 0.05),
                                   positive=True),
        mode=mode, loss=loss, grid_delay=grid_delay, grid_tau=grid_tau, raw=raw)


def load_identify(path: str) -> IdentifySpec:
    return parse_identify(read_toml(path, "identify"), config_name(path),
                          os.path.dirname(os.path.abspath(path)))


def identify(spec: IdentifySpec, out_dir: str | None, progress: bool = True,
             loaded: tuple | None = None) -> dict:
    """Fit the config's logs; write identify.json, plant.toml and the plots when out_dir.
    Estimates that make no valid vehicle (e.g. a fitted inertia no rigid body has) raise a
    DcjaxError after identify.json (with `plant_refused`) and the plots are written.

    loaded: optional (train, test) lists of `FlightLog`s used instead of reading the config's
    files (synthetic logs; the entries then only name them)."""
    say = Progress(progress).say
    fit, result, plant = identify_fit(spec, progress, loaded)
    if out_dir:
        write_outputs(spec, fit, result, plant, out_dir)
        say(f"  wrote {out_dir}/identify.json, " + ("plant.toml, " if plant is not None else "")
            + "loss_surface.png, per_log.png, fit_test.png")
    if plant is None:
        where = f"identify.json and the plots are in {out_dir}" if out_dir else "nothing written"
        raise DcjaxError(f"the identified plant is not a valid vehicle, so there is no plant.toml "
                         f"({result['plant_refused']}); {where}")
    return result


def identify_fit(spec: IdentifySpec, progress: bool = True, loaded: tuple | None = None):
    """The fit of `identify`, writing nothing: (fit, identify.json's record, the plant as a
    `Vehicle` or None when the estimates make no valid vehicle, with `plant_refused` saying
    why)."""
    check_precision("float64")           # identification runs in float64
    say = Progress(progress).say
    t_start = time.perf_counter()
    stages, mark = {}, [t_start]

    def lap(name):           # wall seconds per stage (each ends in a host transfer: no async)
        now = time.perf_counter()
        stages[name] = now - mark[0]
        mark[0] = now

    gap_notes = []
    if loaded is None:
        (train_w, train_gaps), (test_w, test_gaps) = (read_logs_noting_gaps(spec, spec.train),
                                                      read_logs_noting_gaps(spec, spec.test))
        gap_notes = train_gaps + test_gaps
    else:
        train_w, test_w = ([shooting.cut_windows(log, spec.windows, spec.motor_order)
                            for log in logs] for logs in loaded)
    fit = fit_logs(spec, train_w, test_w, say=say, lap=lap)
    result = fit_record(spec, fit)
    try:
        plant = plant_vehicle(spec, fit.joint, fit.joint.get("thrust_scale", fit.scale0))
        result["plant"] = {"thrust_to_weight": float(plant.thrust_to_weight),
                           "motor_gain": float(plant.motor_gain),
                           "mixer_delay": float(plant.mixer_delay)}
    except DcjaxError as exc:     # e.g. a fitted inertia no rigid body has: keep the fit
        plant, result["plant"], result["plant_refused"] = None, None, str(exc)
    result["notes"] = run_notes(spec, result) + gap_notes
    lap("evaluate")
    result["seconds"] = time.perf_counter() - t_start
    result["stage_seconds"] = stages
    say(f"  train NRMSE {fmt_estimate(result['train_nrmse'])}; test NRMSE {fmt_estimate(result['test_nrmse'])} "
        f"({result['seconds']:.1f} s: " + ", ".join(f"{k} {v:.1f}" for k, v in stages.items())
        + ")")
    return fit, result, plant


def fit_record(spec: IdentifySpec, fit: Fit) -> dict:
    """identify.json's body: estimates, spread, per-log records, scores, the model's settings."""
    entries = list(spec.train) + list(spec.test)
    n_logs = len(entries)
    inertia = np.asarray(unpack(spec, jnp.asarray(fit.theta), fit.scale0)[0].inertia)
    mass = float(spec.vehicle.mass)
    drags = ([drag_estimate(fit.data, [i], mass) for i in range(n_logs)]
             if "drag_coeff" in spec.free else None)
    per_log = []
    for i, e in enumerate(entries):
        one = jax.tree.map(lambda x: np.asarray(x)[i:i + 1], fit.data)
        per_log.append({"log": e.label, "path": e.path,
                        "set": "train" if i < fit.n_train else "test",
                        "windows": int(fit.windows[i].start.shape[0]),
                        "command_shift_s": float(fit.windows[i].command_shift),
                        "estimates": (estimates(spec, fit.per_theta[i], fit.scales[i])
                                      | ({"drag_coeff": drags[i]["drag_coeff"]} if drags
                                         else {})),
                        "nrmse": fit.scores.per_log_nrmse[i], "rmse": fit.scores.per_log_rmse[i],
                        "hold_nrmse": hold_nrmse(one, fit.norms[i]),
                        "bias": bias_record(fit.scores.bias[i], inertia)})
    train_est = [p["estimates"] for p in per_log if p["set"] == "train"]
    w = spec.windows
    drag = None if drags is None else {
        "kind": ("the accelerometer's body x, y against the body velocity: a_xy = −(c/m)·v_b,xy "
                 "+ a constant per log and axis; r2: the share of the readings' variance the "
                 "line explains"),
        "r2_train": drag_estimate(fit.data, range(fit.n_train), mass)["drag_r2"],
        "r2_per_log": {e.label: d["drag_r2"] for e, d in zip(entries, drags)}}
    return {
        "provenance": provenance(spec.raw, "identify"),
        "name": spec.name, "vehicle": spec.vehicle_label, "free": list(spec.free),
        "units": {k: UNITS[k] for k in fit.joint},
        "estimates": fit.joint,
        "uncertainty": spread(train_est),
        "per_log": per_log,
        "train_nrmse": fit.scores.train_nrmse,
        "test_nrmse": fit.scores.test_nrmse,
        "test_nrmse_train_bias": fit.scores.test_nrmse_train_bias,
        "train_rmse": fit.scores.train_rmse,
        "test_rmse": fit.scores.test_rmse,
        "rmse_units": RMSE_UNITS,
        "hold_nrmse": {"train": hold_nrmse(*logs_and_norm(fit.data, range(fit.n_train))),
                       "test": hold_nrmse(*logs_and_norm(fit.data, range(fit.n_train, n_logs)))
                       if n_logs > fit.n_train else None},
        "loss": {"grid_best": float(np.min(fit.surface)), "final": fit.final_loss},
        "drag_fit": drag,
        "model": {"window_s": w.window, "stride_s": w.stride, "dt_s": w.dt,
                  "command_hold_s": w.command_hold,
                  "loss": spec.loss,
                  "command_map": spec.command_map,
                  "command_map_source": shooting.COMMAND_MAPS[spec.command_map]["source"],
                  "vbat_ref_V": spec.cmap.vbat_ref, "motor_order": list(spec.motor_order),
                  "gyro_lowpass_hz": w.gyro_lowpass_hz, "acc_lowpass_hz": w.acc_lowpass_hz,
                  "gyro_filter_delay_s": shooting.group_delay(w.gyro_taps(), w.dt),
                  "acc_filter_delay_s": shooting.group_delay(w.acc_taps(), w.dt),
                  "thrust_scale_at_hover": fit.scale0, "gradient_mode": spec.mode,
                  "steps": spec.steps, "learning_rate": spec.learning_rate},
        "notes": [],
        "seconds": None,
    }


def bias_record(beta, inertia) -> dict:
    """A log's profiled bias β (rad/s², body x, y, z) and the body torque J·β (N·m) that would
    hold it (J: the fitted plant's principal inertia)."""
    beta = np.asarray(beta, np.float64)
    return {"angular_acceleration_rad_s2": [float(b) for b in beta],
            "torque_Nm": [float(b) for b in np.asarray(inertia) * beta]}


def write_outputs(spec: IdentifySpec, fit: Fit, result: dict, plant, out_dir: str) -> None:
    """identify.json, plant.toml (when the plant is a vehicle) and the three plots."""
    with replaced_folder(out_dir) as stage:
        _write_outputs(spec, fit, result, plant, stage)


def _write_outputs(spec: IdentifySpec, fit: Fit, result: dict, plant, out_dir: str) -> None:
    from dcjax.commands.identify_plots import plot_fit, plot_per_log, plot_surface

    atomic_write(os.path.join(out_dir, "identify.json"), json.dumps(result, indent=2) + "\n")
    if plant is not None:
        atomic_write(os.path.join(out_dir, "plant.toml"),
                     f"# identified by dcjax identify ({spec.name}); see identify.json\n"
                     + vehicle_toml(plant, fitted=spec.free))
    plot_surface(spec, fit.grid_delay, fit.grid_tau, fit.surface, fit.joint,
                 os.path.join(out_dir, "loss_surface.png"))
    plot_per_log(result, os.path.join(out_dir, "per_log.png"))
    entries = list(spec.train) + list(spec.test)
    shown = fit.n_train if len(entries) > fit.n_train else 0     # a test log when there is one
    one = jax.tree.map(lambda x: x[shown], fit.data)
    vehicle, scale, moment = unpack(spec, jnp.asarray(fit.theta), fit.scale0)
    gyro, acc = shooting.predict(vehicle, scale, spec.cmap, one, spec.windows,
                                 fit.steps_per_window, moment)
    gyro = shooting.with_bias(gyro, jnp.asarray(fit.scores.bias[shown]), one)   # as scored
    plot_fit(jax.tree.map(np.asarray, one), np.asarray(gyro), np.asarray(acc),
             entries[shown].label, "test" if shown else "train",
             os.path.join(out_dir, "fit_test.png"), spec.windows.dt)


def _ms_range(seconds: list) -> str:
    low, high = min(seconds) * 1e3, max(seconds) * 1e3
    return f"{low:g} ms" if low == high else f"{low:g}-{high:g} ms"


def run_notes(spec: IdentifySpec, result: dict) -> list[str]:
    """What a reader of this run's identify.json should know about this fit, from its numbers:
    the model settings it ran with, how far the per-log estimates spread, whether the dead time
    and the motor lag traded against each other across logs, and a refused plant."""
    w, model = spec.windows, result["model"]
    shifts = [p["command_shift_s"] for p in result["per_log"]]
    notes = [
        f"Fitted in {w.window * 1e3:g} ms windows re-initialised from the measured rates, "
        f"predicted in {w.dt * 1e3:g} ms steps; logged commands held {w.command_hold * 1e3:g} "
        f"ms (or one sample interval, if shorter) and moved {_ms_range(shifts)} later so that "
        "mixer_delay does not absorb the hold (per_log[].command_shift_s).",
        (f"IMU filters modelled (gyro {w.gyro_lowpass_hz:g} Hz, accelerometer "
         f"{w.acc_lowpass_hz:g} Hz: {model['gyro_filter_delay_s'] * 1e3:.1f} and "
         f"{model['acc_filter_delay_s'] * 1e3:.1f} ms group delay), so mixer_delay is the "
         "actuation dead time."
         if w.gyro_lowpass_hz or w.acc_lowpass_hz else
         "No IMU filter modelled (model.gyro_lowpass_hz, acc_lowpass_hz): any filter delay "
         "of the flight controller's logged IMU is fitted as part of mixer_delay."),
        "A constant angular-acceleration bias β per log and axis is profiled out of the loss "
        "(per_log[].bias, with the body torque that holds it); it is fitted on every log the "
        "loss scores, test logs included, so test_nrmse has three fitted numbers per test log "
        "and test_nrmse_train_bias scores the test logs with the training logs' mean β.",
    ]
    per = [p["estimates"] for p in result["per_log"] if p["set"] == "train"]
    if len(per) > 1 and "mixer_delay" in spec.free and "motor_gain" in spec.free:
        delay = np.array([e["mixer_delay"] for e in per]) * 1e3
        tau = np.array([e["motor_time_constant"] for e in per]) * 1e3
        total = delay + tau
        notes.append(f"Across the {len(per)} training logs fitted alone: mixer_delay "
                     f"{delay.min():.1f}-{delay.max():.1f} ms, motor time constant "
                     f"{tau.min():.1f}-{tau.max():.1f} ms, their sum {total.min():.1f}-"
                     f"{total.max():.1f} ms.")
        if np.std(total) < 0.5 * min(np.std(delay), np.std(tau)) and np.std(delay) > 0:
            notes.append("The dead time and the motor time constant trade against each other "
                         "across logs (their sum varies less than half as much as either): "
                         "these logs fix the total lag better than its split. Read "
                         "mixer_delay and motor_time_constant together, with the uncertainty.")
    if result.get("drag_fit"):
        notes.append(f"drag_coeff is fitted in closed form, apart from the windows' loss: the "
                     f"accelerometer's body x, y against the body velocity (the thrust has no "
                     f"body x, y part), r² {result['drag_fit']['r2_train']:.2f} on the training "
                     f"logs (drag_fit).")
    if result.get("plant_refused"):
        notes.append(f"No plant.toml: the estimates make no valid vehicle "
                     f"({result['plant_refused']}).")
    return notes


def evaluate(spec: IdentifySpec, plant_path: str, out_dir: str | None,
             progress: bool = True) -> dict:
    """Score a vehicle file on the config's logs without fitting (NRMSE per log and set)."""
    from dcjax.commands.vehicle_file import load_vehicle

    plant = load_vehicle(plant_path, dtype=jnp.float64)
    spec_p = dataclasses.replace(spec, vehicle=plant, free=("thrust_scale",))
    scale = scale_of_plant(spec_p, plant)
    train_w, test_w = read_logs(spec_p, spec_p.train), read_logs(spec_p, spec_p.test)
    all_w = train_w + test_w
    steps_pw = max(shooting.window_steps(w) for w in all_w)
    data = jax.tree.map(jnp.asarray, shooting.stack_windows(all_w))
    _, sums_fn, _, _ = make_programs(spec_p, steps_pw)
    theta = np.zeros(1)           # the only free coordinate, log(scale / the plant's): 0
    n_train = len(train_w)
    scores = score_logs(sums_fn, theta, data, scale, n_train)
    entries = list(spec.train) + list(spec.test)
    per_log = [{"log": e.label, "path": e.path, "set": "train" if i < n_train else "test",
                "nrmse": scores.per_log_nrmse[i], "rmse": scores.per_log_rmse[i],
                "bias": bias_record(scores.bias[i], plant.inertia)}
               for i, e in enumerate(entries)]
    sets = {"train_nrmse": scores.train_nrmse, "test_nrmse": scores.test_nrmse,
            "test_nrmse_train_bias": scores.test_nrmse_train_bias,
            "train_rmse": scores.train_rmse, "test_rmse": scores.test_rmse,
            "rmse_units": RMSE_UNITS}
    result = {"provenance": provenance(spec.raw, "identify --evaluate"), "plant": plant_path,
              "thrust_scale": scale, "mixer_delay": float(plant.mixer_delay),
              "motor_gain": float(plant.motor_gain),
              "flapping_moment": float(plant.flapping_moment), "arm": float(plant.arm),
              "kappa": float(plant.kappa), "drag_coeff": float(plant.drag_coeff), **sets,
              "per_log": per_log}
    if progress:
        print(f"evaluate {plant_path} on {spec.name}: train NRMSE {fmt_estimate(sets['train_nrmse'])}; "
              f"test NRMSE {fmt_estimate(sets['test_nrmse'])}")
    if out_dir:
        os.makedirs(out_dir, exist_ok=True)
        atomic_write(os.path.join(out_dir, "evaluate.json"), json.dumps(result, indent=2) + "\n")
    return result


def run_identify_file(path: str, out_dir: str | None = None, evaluate_plant: str | None = None,
                      progress: bool = True) -> dict:
    spec = load_identify(path)
    out_dir = writable_folder(out_dir or os.path.join("results", spec.name))
    if evaluate_plant:
        return evaluate(spec, evaluate_plant, out_dir, progress)
    return identify(spec, out_dir, progress)
