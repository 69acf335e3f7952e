"""`dcjax identify`: a vehicle's actuation delay, motor lag and thrust scale from its flight logs.

The model is `dcjax.sysid.shooting` (docs/model.md §8). The fit:
1. the loss over a (mixer_delay × motor time constant) grid, in one batched call, at the
   thrust scale that matches the mean accelerometer (closed form);
2. Adam (optax) from the grid's best point, with reverse- or forward-mode gradients, on all
   training logs jointly;
3. the same fit on every log alone, vmapped over logs, for the per-log estimates and their
   spread (the `uncertainty`).
Outputs: identify.json, plant.toml (the base vehicle with the identified values) and three
plots. `--evaluate PLANT.toml` scores a vehicle on the config's logs without fitting.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax

from dcjax.commands.config import parse_grid_axis, parse_int, parse_vehicle, provenance
from dcjax.commands.files import atomic_write, config_name, read_toml
from dcjax.commands.vehicle_file import vehicle_toml
from dcjax.errors import DcjaxError, check_keys, check_number, show
from dcjax.model.vehicle import GRAVITY, Vehicle, make_vehicle
from dcjax.sim import runner
from dcjax.sysid import shooting
from dcjax.sysid.flightlog import FORMATS, load_log

FREE = ("mixer_delay", "motor_gain", "thrust_scale", "inertia", "flapping_moment", "arm",
        "kappa")
# θ layout: the unconstrained coordinates each free parameter is optimised in.
WIDTH = {"mixer_delay": 1, "motor_gain": 1, "thrust_scale": 1, "inertia": 3,
         "flapping_moment": 1, "arm": 1, "kappa": 1}
DELAY_UNIT = 0.01          # s: mixer_delay = θ · 10 ms
TAU_UNIT = 0.05            # s: 1/λ_η = 50 ms · e^θ
MOMENT_UNIT = 1e-4         # N·m/(m/s): flapping_moment = θ · 1e-4 (a Crazyflie's is ~3e-4)
MODES = ("reverse", "forward")
# "likelihood": Gaussian maximum likelihood with an unknown noise variance per channel, i.e. the
# mean over channels of log NRMSE² (the concentrated likelihood); each channel counts by how
# well the model can explain it. "nrmse": the plain mean of NRMSE², every channel equal.
LOSSES = ("likelihood", "nrmse")
GRID_BATCH = 8             # grid points evaluated together (memory ∝ this × the logs' length)
TOP_KEYS = {"name", "vehicle", "format", "columns", "acc_unit", "motor_order", "free", "logs",
            "model", "fit"}
MODEL_KEYS = {"window", "stride", "dt", "min_altitude", "skip", "command_hold", "command_map",
              "vbat_ref", "max_delay", "gyro_lowpass_hz", "acc_lowpass_hz"}
FIT_KEYS = {"steps", "learning_rate", "mode", "loss", "grid"}
NOTES = [
    "Sampling: NanoBench logs are 100 Hz rows aligned from onboard streams received at ~76-90 Hz "
    "(see each file's metadata row_counts), interpolated onto the Vicon clock. The 500 Hz mixer "
    "command is seen only through these samples, so its content above ~40 Hz is aliased into "
    "the band; the fit resolves a delay only through the phase of the 1-15 Hz response. On a "
    "synthetic 100 Hz log of dcjax's own Comb. DC closed loop this alone leaves a gyro NRMSE of "
    "0.45-0.7 at the true plant (acc z 0.03), which is why the default loss weights each channel "
    "by its own fit (fit.loss = 'likelihood'; docs/model.md section 8).",
    "Command timing: a logged command is held by the mixer for model.command_hold (default "
    "1/mixer_hz) from its time stamp; the model moves the commands (hold - dt)/2 later so that "
    "the fitted mixer_delay does not absorb the hold.",
    "Windows: each prediction is re-initialised from the measured rates every window (default "
    "50 ms). Longer windows accumulate the aliased command into a drift; at 200 ms the true "
    "plant was no longer the loss minimum on synthetic 100 Hz logs.",
    "Filters: the Crazyflie firmware low-passes the gyro (2nd-order Butterworth, 80 Hz: 2.8 ms "
    "group delay) and the accelerometer (30 Hz: 7.5 ms) at its 1 kHz sensor rate before logging. "
    "With model.gyro_lowpass_hz / acc_lowpass_hz the predictions go through the same filters, so "
    "mixer_delay is the actuation dead time; without them it also holds the filters' delays (on "
    "synthetic 100 Hz logs with these filters: +3.2 to +4.5 ms). Not modelled: the BMI088's own "
    "internal filters and any misalignment between the motor and IMU log streams, which still "
    "add to the apparent dead time.",
    "Thrust scale: relative to the base vehicle's mass (acc_z = T/m), so it also absorbs a mass "
    "error; thrust_to_weight in plant.toml is 4·scale·f(full command)/(m|g|) at vbat_ref.",
    "Bias: a constant angular-acceleration bias per log and axis (centre-of-mass offset, rotor "
    "mismatch) is profiled out in closed form, not reported as a parameter.",
    "Flapping moment (when free): a moment c·(v_b × e_z) tilting the vehicle away from its "
    "horizontal body velocity (blade flapping, rotor drag off the centre of mass), with v_b from "
    "the differentiated position held over each window. plant.toml carries it as "
    "flapping_moment; sweep, tune and margin then fly it (SimConfig.flapping).",
    "Torque gain and the lag split: with the torque gain free (arm and kappa, or inertia), the "
    "NanoBench circles fit far better (roll/pitch NRMSE 0.33/0.31 against 0.50/0.40) at 0.42x "
    "the base's arm, but mixer_delay and the motor time constant then trade along a ridge "
    "(per circle 8-34 ms against 1-38 ms, their sum 30-50 ms): at 100 Hz behind these filters "
    "a dead time and a short lag are not told apart once the gain is free. Read mixer_delay "
    "and motor_time_constant together with the per-log spread (uncertainty).",
]


@dataclasses.dataclass(frozen=True)
class LogEntry:
    path: str
    start: float | None = None
    stop: float | None = None

    @property
    def label(self) -> str:
        return os.path.splitext(os.path.basename(self.path))[0]


@dataclasses.dataclass(frozen=True)
class IdentifySpec:
    name: str
    vehicle_label: str
    vehicle: Vehicle
    fmt: str
    columns: dict | None
    acc_unit: str | None
    motor_order: tuple
    free: tuple
    train: tuple
    test: tuple
    windows: shooting.WindowSpec
    cmap: shooting.CommandMap
    command_map: str
    max_delay: float
    steps: int
    learning_rate: float
    mode: str
    loss: str
    grid_delay: np.ndarray
    grid_tau: np.ndarray
    raw: dict


def _log_entries(where: str, value, config_dir: str) -> tuple:
    if not isinstance(value, list):
        raise DcjaxError(f"{where} must be a list of log paths or {{path, start, stop}} tables, "
                         f"got {show(value)}")
    out = []
    for i, entry in enumerate(value):
        w = f"{where}[{i}]"
        if isinstance(entry, str):
            entry = {"path": entry}
        if not isinstance(entry, dict) or "path" not in entry:
            raise DcjaxError(f"{w} must be a path or a table {{path, start, stop}}, got {show(entry)}")
        check_keys(w, entry, {"path", "start", "stop"})
        path = entry["path"]
        if not isinstance(path, str):
            raise DcjaxError(f"{w}.path must be a string, got {show(path)}")
        path = path if os.path.isabs(path) else os.path.normpath(os.path.join(config_dir, path))
        bounds = {k: check_number(f"{w}.{k}", entry[k]) for k in ("start", "stop") if k in entry}
        out.append(LogEntry(path, **bounds))
    return tuple(out)


def parse_identify(raw: dict, name: str = "identify", config_dir: str = ".") -> IdentifySpec:
    """An identify config (the shared vocabulary plus [logs], [model], [fit]); DcjaxError on
    anything unknown or out of range, naming the key and the value."""
    check_keys("identify config", raw, TOP_KEYS)
    label, vehicle = parse_vehicle("vehicle", raw.get("vehicle", "crazyflie"), config_dir,
                                   dtype=jnp.float64)
    columns = raw.get("columns")
    fmt = raw.get("format", "nanobench" if columns is None else "columns")
    if columns is None and fmt not in FORMATS:
        raise DcjaxError(f"format must be one of {sorted(FORMATS)} (or give a [columns] table), "
                         f"got {show(fmt)}")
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
    train = _log_entries("logs.train", logs["train"], config_dir)
    test = _log_entries("logs.test", logs.get("test", []), config_dir)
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
        name=raw.get("name", name), vehicle_label=label, vehicle=vehicle, fmt=fmt,
        columns=columns, acc_unit=raw.get("acc_unit"), motor_order=tuple(order), free=tuple(free),
        train=train, test=test, windows=windows, cmap=cmap, command_map=cmap_name,
        max_delay=max_delay, steps=parse_int("fit.steps", fit.get("steps", 300), minimum=0),
        learning_rate=check_number("fit.learning_rate", fit.get("learning_rate", 0.05),
                                   positive=True),
        mode=mode, loss=loss, grid_delay=grid_delay, grid_tau=grid_tau, raw=raw)


def load_identify(path: str) -> IdentifySpec:
    return parse_identify(read_toml(path, "identify"), config_name(path),
                          os.path.dirname(os.path.abspath(path)))


# ---- data ---------------------------------------------------------------------------------------

def read_logs(spec: IdentifySpec, entries) -> list:
    """Each entry's windows (DcjaxError naming the file if it cannot be used)."""
    out = []
    for e in entries:
        log = load_log(e.path, spec.fmt if spec.columns is None else "columns", spec.columns,
                       spec.acc_unit, start=e.start, stop=e.stop)
        out.append(shooting.cut_windows(log, spec.windows, spec.motor_order))
    return out


def channel_variance(data: shooting.LogWindows) -> np.ndarray:
    """Variance of each channel's masked measurements (the NRMSE's normaliser), (4,)."""
    m = np.asarray(data.mask)
    n = m.sum()
    gyro, acc = np.asarray(data.gyro), np.asarray(data.acc_z)
    mean_g = np.sum(m[..., None] * gyro, axis=tuple(range(m.ndim))) / n
    var_g = np.sum(m[..., None] * (gyro - mean_g) ** 2, axis=tuple(range(m.ndim))) / n
    mean_a = np.sum(m * acc) / n
    return np.append(var_g, np.sum(m * (acc - mean_a) ** 2) / n)


def hover_scale(spec: IdentifySpec, data: shooting.LogWindows) -> float:
    """The thrust scale that makes the mean predicted acc_z equal the measured mean."""
    m = np.asarray(data.mask)
    lead = m.shape[:-2]
    thrust = np.asarray(shooting.rotor_thrust(np.asarray(data.command), np.asarray(data.vbat),
                                           spec.cmap.coefficients, spec.cmap.vbat_ref, 1.0))
    total = thrust.sum(-1)
    ticks = np.asarray(data.start)[..., None] + np.asarray(data.offset)
    at = np.take_along_axis(total.reshape(lead + (-1,)), ticks.reshape(lead + (-1,)),
                            axis=-1).reshape(m.shape)
    return float(np.sum(m * np.asarray(data.acc_z)) * float(spec.vehicle.mass)
                 / np.sum(m * at))


# ---- parameters ---------------------------------------------------------------------------------

def theta_size(free) -> int:
    return sum(WIDTH[f] for f in free)


def unpack(spec: IdentifySpec, theta, scale0):
    """(vehicle, thrust_scale, flapping_moment) at θ: the base vehicle with the free
    parameters replaced (a fixed flapping_moment is the base vehicle's)."""
    values, i = {}, 0
    for f in spec.free:
        values[f] = theta[i:i + WIDTH[f]]
        i += WIDTH[f]
    v = spec.vehicle
    # |θ|: a delay reflected at 0 keeps its gradient (a clip would stall a step below 0)
    delay = (jnp.minimum(DELAY_UNIT * jnp.abs(values["mixer_delay"][0]), spec.max_delay)
             if "mixer_delay" in values else v.mixer_delay)
    gain = (1.0 / (TAU_UNIT * jnp.exp(values["motor_gain"][0])) if "motor_gain" in values
            else v.motor_gain)
    inertia = v.inertia * jnp.exp(values["inertia"]) if "inertia" in values else v.inertia
    # arm and κ scale the roll/pitch and the yaw torque of given thrusts (the X-quad wrench)
    arm = v.arm * jnp.exp(values["arm"][0]) if "arm" in values else v.arm
    kappa = v.kappa * jnp.exp(values["kappa"][0]) if "kappa" in values else v.kappa
    scale = scale0 * jnp.exp(values["thrust_scale"][0]) if "thrust_scale" in values else scale0
    moment = (MOMENT_UNIT * values["flapping_moment"][0] if "flapping_moment" in values
              else v.flapping_moment)
    return (dataclasses.replace(v, mixer_delay=delay, motor_gain=gain, inertia=inertia, arm=arm,
                                kappa=kappa), scale, moment)


def theta_at(spec: IdentifySpec, mixer_delay, time_constant) -> np.ndarray:
    """θ with the given delay and motor time constant, the rest at the base / hover scale."""
    parts = []
    for f in spec.free:
        parts.append({"mixer_delay": [mixer_delay / DELAY_UNIT],
                      "motor_gain": [math.log(time_constant / TAU_UNIT)],
                      "thrust_scale": [0.0], "inertia": [0.0, 0.0, 0.0],
                      "flapping_moment": [0.0], "arm": [0.0], "kappa": [0.0]}[f])
    return np.concatenate(parts).astype(np.float64)


def estimates(spec: IdentifySpec, theta, scale0) -> dict:
    """The free parameters at θ in SI units (plus the motor time constant 1/λ_η)."""
    v, scale, moment = unpack(spec, jnp.asarray(theta), scale0)
    out = {}
    if "mixer_delay" in spec.free:
        out["mixer_delay"] = float(v.mixer_delay)
    if "motor_gain" in spec.free:
        out["motor_gain"] = float(v.motor_gain)
        out["motor_time_constant"] = 1.0 / float(v.motor_gain)
    if "thrust_scale" in spec.free:
        out["thrust_scale"] = float(scale)
    if "inertia" in spec.free:
        out["inertia"] = [float(x) for x in np.asarray(v.inertia)]
    if "flapping_moment" in spec.free:
        out["flapping_moment"] = float(moment)
    for f in ("arm", "kappa"):
        if f in spec.free:
            out[f] = float(getattr(v, f))
    return out


UNITS = {"mixer_delay": "s", "motor_gain": "1/s", "motor_time_constant": "s",
         "thrust_scale": "1 (times the command map)", "inertia": "kg m²",
         "flapping_moment": "N m per m/s (the moment c·(v_b × e_z))", "arm": "m",
         "kappa": "m (rotor torque / thrust)"}


# ---- the loss and the fit -----------------------------------------------------------------------

def make_programs(spec: IdentifySpec, steps_per_window: int):
    """Jitted (loss, sums, fit) for logs stacked on a leading axis. loss and fit nest in the
    grid and per-log programs, and XLA's options go on the outermost program only, so a
    top-level call of either should wrap it in `runner.jit` (as the joint fit does).

    loss(θ, data, norm, scale0): mean over the 4 channels of Σ r²/(n·var) (NRMSE²).
    fit(θ0, data, norm, scale0): Adam for spec.steps iterations → (θ, loss per iteration).
    """
    def sums(theta, data, scale0):
        vehicle, scale, moment = unpack(spec, theta, scale0)
        return jax.vmap(lambda d: shooting.residual_sums(vehicle, scale, spec.cmap, d, spec.windows,
                                                      steps_per_window, moment))(data)

    def loss(theta, data, norm, scale0):
        sq, n, _ = sums(theta, data, scale0)
        per_channel = jnp.sum(sq, axis=0) / (jnp.sum(n) * norm)    # NRMSE² per channel
        if spec.loss == "likelihood":
            return jnp.mean(jnp.log(per_channel))
        return jnp.mean(per_channel)

    if spec.mode == "reverse":
        value_and_grad = jax.value_and_grad(loss)
    else:
        def value_and_grad(theta, *args):
            return loss(theta, *args), jax.jacfwd(loss)(theta, *args)

    opt = optax.adam(spec.learning_rate)

    def fit(theta0, data, norm, scale0):
        def step(carry, _):
            theta, state = carry
            value, grad = value_and_grad(theta, data, norm, scale0)
            updates, state = opt.update(grad, state)
            return (optax.apply_updates(theta, updates), state), value
        (theta, _), history = jax.lax.scan(step, (theta0, opt.init(theta0)), length=spec.steps)
        return theta, history

    return jax.jit(loss), runner.jit(sums), jax.jit(fit), value_and_grad


def _nrmse_of(sq, n, idx, norm) -> dict:
    """NRMSE per channel of the logs `idx`: sqrt(Σ r²/(n·var)) with var the normaliser."""
    idx = np.asarray(idx)
    value = np.sqrt(sq[idx].sum(axis=0) / (n[idx].sum() * norm))
    return {c: float(x) for c, x in zip(shooting.CHANNELS, value)}


RMSE_UNITS = {"gyro_x": "rad/s", "gyro_y": "rad/s", "gyro_z": "rad/s", "acc_z": "m/s²"}


@dataclasses.dataclass(frozen=True)
class Scores:
    """NRMSE (each set normalised by its own variance) and RMSE (SI units, RMSE_UNITS) per
    channel: per log (lists), over the train logs and over the test logs (None without any)."""

    per_log_nrmse: list
    train_nrmse: dict
    test_nrmse: dict | None
    per_log_rmse: list
    train_rmse: dict
    test_rmse: dict | None


def score_logs(sums_fn, theta, data_all: shooting.LogWindows, scale0, n_train: int) -> Scores:
    """The `Scores` at θ of every stacked log and of the train and test sets, from one
    evaluation of all logs. The RMSE says what the NRMSE's normaliser hides: a set whose
    flights move less on an axis has a larger NRMSE for the same error."""
    sq, n, _ = (np.asarray(x) for x in sums_fn(jnp.asarray(theta), data_all, scale0))
    host = jax.tree.map(np.asarray, data_all)
    norm_of = lambda idx: _set_and_norm(host, idx)[1]  # noqa: E731
    rmse_of = lambda idx: _nrmse_of(sq, n, idx, np.ones(len(shooting.CHANNELS)))  # noqa: E731
    n_logs = sq.shape[0]
    train = list(range(n_train))
    test = list(range(n_train, n_logs))
    return Scores(per_log_nrmse=[_nrmse_of(sq, n, [i], norm_of([i])) for i in range(n_logs)],
                  train_nrmse=_nrmse_of(sq, n, train, norm_of(train)),
                  test_nrmse=_nrmse_of(sq, n, test, norm_of(test)) if test else None,
                  per_log_rmse=[rmse_of([i]) for i in range(n_logs)],
                  train_rmse=rmse_of(train), test_rmse=rmse_of(test) if test else None)


def _set_and_norm(data_all: shooting.LogWindows, idx):
    """The stacked logs `idx` (on the host) and their variance normaliser."""
    host = jax.tree.map(lambda x: np.asarray(x)[np.asarray(idx)], data_all)
    return host, channel_variance(host)


def hold_nrmse(data: shooting.LogWindows, norm) -> dict:
    """The reference a model must beat: rates held at their window-start value."""
    m = np.asarray(data.mask)
    r = np.asarray(data.gyro) - np.asarray(data.omega0)[..., None, :]
    axes = tuple(range(m.ndim))
    value = np.sqrt(np.sum(m[..., None] * r * r, axis=axes) / m.sum() / norm[:3])
    return {c: float(x) for c, x in zip(shooting.CHANNELS[:3], value)}


def full_command_thrust(spec: IdentifySpec) -> float:
    """One rotor's thrust (N) at the full command and vbat_ref, at unit scale."""
    full = shooting.rotor_thrust(np.full((1, 4), spec.cmap.full_scale),
                              np.full((1,), spec.cmap.vbat_ref or 1.0), spec.cmap.coefficients,
                              spec.cmap.vbat_ref, 1.0)
    return float(np.asarray(full)[0, 0])


def plant_vehicle(spec: IdentifySpec, est: dict, scale: float) -> Vehicle:
    """The base vehicle with the identified values (a valid Vehicle: make_vehicle checks it)."""
    v = spec.vehicle
    tw = 4.0 * scale * full_command_thrust(spec) / (float(v.mass) * GRAVITY)
    params = dict(mass=float(v.mass), inertia=est.get("inertia", np.asarray(v.inertia).tolist()),
                  arm=est.get("arm", float(v.arm)), kappa=est.get("kappa", float(v.kappa)),
                  thrust_to_weight=tw,
                  motor_gain=est.get("motor_gain", float(v.motor_gain)),
                  mixer_delay=est.get("mixer_delay", float(v.mixer_delay)),
                  position_delay=float(v.position_delay), drag_coeff=float(v.drag_coeff),
                  flapping_moment=est.get("flapping_moment", float(v.flapping_moment)),
                  name=spec.name, position_hz=v.position_hz, attitude_hz=v.attitude_hz,
                  mixer_hz=v.mixer_hz)
    return make_vehicle(dtype=jnp.float64, **params)


def scale_of_plant(spec: IdentifySpec, vehicle: Vehicle) -> float:
    """The command map's scale a plant's thrust_to_weight implies (inverse of plant_vehicle)."""
    return float(vehicle.thrust_to_weight) * float(vehicle.mass) * GRAVITY / (
        4.0 * full_command_thrust(spec))


def grid_thetas(spec: IdentifySpec):
    """The (Δ_η × 1/λ_η) grid: its two meshgrids and θ at each point (rest at base / hover)."""
    dd, tt = np.meshgrid(spec.grid_delay, spec.grid_tau, indexing="ij")
    return dd, tt, np.stack([theta_at(spec, d, t) for d, t in zip(dd.ravel(), tt.ravel())])


def _grid_losses(loss_fn):
    """loss at many θ (G, P) → (G,); lax.map in batches of GRID_BATCH bounds the memory (a
    full vmap holds every grid point's rotor-thrust history at once)."""
    return lambda th, d, n, s: jax.lax.map(lambda t: loss_fn(t, d, n, s), th,
                                           batch_size=GRID_BATCH)


def grid_program(loss_fn):
    """The loss at many θ on one set of stacked logs, in one compiled call."""
    return runner.jit(_grid_losses(loss_fn))


def fit_each(data_all: shooting.LogWindows, thetas, loss_fn, fit_fn, spec: IdentifySpec):
    """Every stacked log fitted alone, each with its own normaliser and hover scale, from its
    own best grid point: the grid, then the fit, each vmapped over the logs and sharded over
    the local devices (the logs padded to a multiple of their count by repeating the last).

    Returns (θ per log, normaliser per log, hover scale per log)."""
    n_logs = int(np.asarray(data_all.start).shape[0])
    host = jax.tree.map(np.asarray, data_all)
    one = lambda i: jax.tree.map(lambda x: x[i:i + 1], host)  # noqa: E731
    norms = np.stack([channel_variance(one(i)) for i in range(n_logs)])
    scales = np.array([hover_scale(spec, one(i)) for i in range(n_logs)])
    n_dev = len(runner.devices_of())
    size = runner.padded_size(n_logs, n_dev)
    singles, norms_p, scales_p = runner.pad_rows(
        (jax.tree.map(lambda x: x[:, None], host), norms, scales), size)
    grids = runner.sharded_jit(jax.vmap(_grid_losses(loss_fn), in_axes=(None, 0, 0, 0)),
                               (False, True, True, True), replicated_out=False)
    surfaces = np.asarray(grids(jnp.asarray(thetas), singles, norms_p, scales_p))
    starts = thetas[np.argmin(surfaces, axis=1)]
    fits = runner.sharded_jit(jax.vmap(fit_fn), (True, True, True, True),
                              replicated_out=False)
    per_theta, _ = fits(jnp.asarray(starts), singles, norms_p, scales_p)
    return np.asarray(per_theta)[:n_logs], norms, scales


def identify_each(spec: IdentifySpec, logs: list) -> list:
    """The estimates of each `FlightLog` fitted alone (no joint fit, nothing written): the
    per-log part of `identify`, for logs of different plants (synthetic recovery checks)."""
    windows = [shooting.cut_windows(log, spec.windows, spec.motor_order) for log in logs]
    data = jax.tree.map(jnp.asarray, shooting.stack_windows(windows))
    loss_fn, _, fit_fn, _ = make_programs(spec, max(shooting.window_steps(w) for w in windows))
    per_theta, _, scales = fit_each(data, grid_thetas(spec)[2], loss_fn, fit_fn, spec)
    return [estimates(spec, th, sc) for th, sc in zip(per_theta, scales)]


def identify(spec: IdentifySpec, out_dir: str | None, progress: bool = True,
             loaded: tuple | None = None) -> dict:
    """Fit the config's logs; write identify.json, plant.toml and the plots when out_dir.
    Estimates that make no valid vehicle (e.g. a fitted inertia no rigid body has) raise a
    DcjaxError after identify.json (with `plant_refused`) and the plots are written.

    loaded: optional (train, test) lists of `FlightLog`s used instead of reading the config's
    files (synthetic logs; the entries then only name them)."""
    t_start = time.perf_counter()
    stages, mark = {}, [t_start]

    def lap(name):           # wall seconds per stage (each ends in a host transfer: no async)
        now = time.perf_counter()
        stages[name] = now - mark[0]
        mark[0] = now

    say = print if progress else (lambda *a, **k: None)
    if loaded is None:
        train_w, test_w = read_logs(spec, spec.train), read_logs(spec, spec.test)
    else:
        train_w, test_w = ([shooting.cut_windows(log, spec.windows, spec.motor_order) for log in logs]
                           for logs in loaded)
    all_w = train_w + test_w
    steps_pw = max(shooting.window_steps(w) for w in all_w)
    stacked = shooting.stack_windows(all_w)
    data_all = jax.tree.map(jnp.asarray, stacked)
    n_train = len(train_w)
    take = lambda d, idx: jax.tree.map(lambda x: x[np.asarray(idx)], d)  # noqa: E731
    data_train = take(data_all, range(n_train))
    norm_train = channel_variance(jax.tree.map(np.asarray, data_train))
    scale0 = hover_scale(spec, jax.tree.map(np.asarray, data_train))
    loss_fn, sums_fn, fit_fn, _ = make_programs(spec, steps_pw)
    lap("read_logs")
    say(f"identify {spec.name}: {n_train} train + {len(test_w)} test logs, "
        f"{int(np.asarray(stacked.mask).sum())} samples in {int(np.asarray(stacked.start).size)} "
        f"windows; free {list(spec.free)}")

    # 1. the loss surface, one batched call over the grid
    dd, tt, thetas = grid_thetas(spec)
    grid_loss = grid_program(loss_fn)
    surface = np.asarray(grid_loss(jnp.asarray(thetas), data_train, norm_train,
                                   scale0)).reshape(dd.shape)
    if not np.all(np.isfinite(surface)):
        raise DcjaxError("the loss is not finite on part of the grid: check the logs' units")
    i_best = np.unravel_index(np.argmin(surface), surface.shape)
    theta0 = thetas[np.argmin(surface.ravel())]
    lap("grid")
    say(f"  grid {surface.size} points: best mixer_delay {dd[i_best] * 1e3:.1f} ms, "
        f"time constant {tt[i_best] * 1e3:.1f} ms, loss {surface[i_best]:.4f}")

    # 2. the joint fit on the training logs
    theta, history = runner.jit(fit_fn)(jnp.asarray(theta0), data_train, norm_train, scale0)
    theta = np.asarray(theta)
    if not np.all(np.isfinite(theta)):
        raise DcjaxError("the fit diverged (non-finite parameters): lower fit.learning_rate")
    joint = estimates(spec, theta, scale0)
    lap("joint_fit")
    say("  joint fit: " + ", ".join(f"{k} {_fmt(v)}" for k, v in joint.items()))

    # 3. every log alone
    per_theta, norms, scales = fit_each(data_all, thetas, loss_fn, fit_fn, spec)
    lap("per_log_fits")

    scores = score_logs(sums_fn, theta, data_all, scale0, n_train)
    entries = list(spec.train) + list(spec.test)
    sets = ["train"] * n_train + ["test"] * len(test_w)
    per_log = []
    for i, (e, s) in enumerate(zip(entries, sets)):
        one = take(data_all, [i])
        per_log.append({"log": e.label, "path": e.path, "set": s,
                        "windows": int(all_w[i].start.shape[0]),
                        "estimates": estimates(spec, per_theta[i], scales[i]),
                        "nrmse": scores.per_log_nrmse[i], "rmse": scores.per_log_rmse[i],
                        "hold_nrmse": hold_nrmse(jax.tree.map(np.asarray, one), norms[i])})
    train_est = [p["estimates"] for p in per_log if p["set"] == "train"]
    result = {
        "provenance": provenance(spec.raw, "identify"),
        "name": spec.name, "vehicle": spec.vehicle_label, "free": list(spec.free),
        "units": {k: UNITS[k] for k in joint},
        "estimates": joint,
        "uncertainty": spread(train_est),
        "per_log": per_log,
        "train_nrmse": scores.train_nrmse,
        "test_nrmse": scores.test_nrmse,
        "train_rmse": scores.train_rmse,
        "test_rmse": scores.test_rmse,
        "rmse_units": RMSE_UNITS,
        "hold_nrmse": {"train": hold_nrmse(*_set_and_norm(data_all, range(n_train))),
                       "test": hold_nrmse(*_set_and_norm(data_all, range(n_train, len(all_w))))
                       if test_w else None},
        "loss": {"grid_best": float(surface[i_best]), "final": float(np.asarray(history)[-1])
                 if spec.steps else None},
        "model": {"window_s": spec.windows.window, "stride_s": spec.windows.stride,
                  "dt_s": spec.windows.dt, "command_hold_s": spec.windows.command_hold,
                  "command_shift_s": shooting.command_shift(spec.windows), "loss": spec.loss,
                  "command_map": spec.command_map,
                  "command_map_source": shooting.COMMAND_MAPS[spec.command_map]["source"],
                  "vbat_ref_V": spec.cmap.vbat_ref, "motor_order": list(spec.motor_order),
                  "gyro_lowpass_hz": spec.windows.gyro_lowpass_hz,
                  "acc_lowpass_hz": spec.windows.acc_lowpass_hz,
                  "gyro_filter_delay_s": shooting.group_delay(spec.windows.gyro_taps(),
                                                           spec.windows.dt),
                  "acc_filter_delay_s": shooting.group_delay(spec.windows.acc_taps(),
                                                          spec.windows.dt),
                  "thrust_scale_at_hover": scale0, "gradient_mode": spec.mode,
                  "steps": spec.steps, "learning_rate": spec.learning_rate},
        "notes": NOTES,
        "seconds": None,
    }
    try:
        plant = plant_vehicle(spec, joint, joint.get("thrust_scale", scale0))
        result["plant"] = {"thrust_to_weight": float(plant.thrust_to_weight),
                           "motor_gain": float(plant.motor_gain),
                           "mixer_delay": float(plant.mixer_delay)}
    except DcjaxError as exc:     # e.g. a fitted inertia no rigid body has: keep the fit
        plant, result["plant"], result["plant_refused"] = None, None, str(exc)
    lap("evaluate")
    result["seconds"] = time.perf_counter() - t_start
    result["stage_seconds"] = stages
    say(f"  train NRMSE {_fmt(result['train_nrmse'])}; test NRMSE {_fmt(result['test_nrmse'])} "
        f"({result['seconds']:.1f} s: " + ", ".join(f"{k} {v:.1f}" for k, v in stages.items())
        + ")")
    if out_dir:
        os.makedirs(out_dir, exist_ok=True)
        atomic_write(os.path.join(out_dir, "identify.json"), json.dumps(result, indent=2) + "\n")
        if plant is not None:
            atomic_write(os.path.join(out_dir, "plant.toml"),
                         f"# identified by dcjax identify ({spec.name}); see identify.json\n"
                         + vehicle_toml(plant))
        from dcjax.commands.identify_plots import plot_fit, plot_per_log, plot_surface
        plot_surface(spec, dd, tt, surface, joint, os.path.join(out_dir, "loss_surface.png"))
        plot_per_log(result, os.path.join(out_dir, "per_log.png"))
        show_i = n_train if test_w else 0
        one = jax.tree.map(lambda x: x[show_i], data_all)
        vehicle, scale, moment = unpack(spec, jnp.asarray(theta), scale0)
        gyro, acc = shooting.predict(vehicle, scale, spec.cmap, one, spec.windows, steps_pw,
                                  moment)
        plot_fit(jax.tree.map(np.asarray, one), np.asarray(gyro),
                 np.asarray(acc), entries[show_i].label, sets[show_i],
                 os.path.join(out_dir, "fit_test.png"))
        say(f"  wrote {out_dir}/identify.json, " + ("plant.toml, " if plant is not None else "")
            + "loss_surface.png, per_log.png, fit_test.png")
    if plant is None:
        where = f"identify.json and the plots are in {out_dir}" if out_dir else "nothing written"
        raise DcjaxError(f"the identified plant is not a valid vehicle, so there is no plant.toml "
                         f"({result['plant_refused']}); {where}")
    return result


def spread(per_log_estimates: list) -> dict:
    """Sample std (ddof 1), min and max of each estimate over logs fitted alone."""
    out = {"kind": (f"sample standard deviation (and min, max) of the estimates of the "
                    f"{len(per_log_estimates)} training logs, each fitted alone: the spread "
                    f"across flights, not a confidence interval")}
    if not per_log_estimates:
        return out
    for key in per_log_estimates[0]:
        vals = np.array([e[key] for e in per_log_estimates], np.float64)
        std = vals.std(axis=0, ddof=1) if len(vals) > 1 else np.full(vals.shape[1:], np.nan)
        out[key] = {"std": _plain(std), "min": _plain(vals.min(axis=0)),
                    "max": _plain(vals.max(axis=0))}
    return out


def _plain(x):
    x = np.asarray(x)
    if x.ndim == 0:
        return None if not np.isfinite(x) else float(x)
    return [None if not np.isfinite(v) else float(v) for v in x]


def _fmt(v):
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k} {_fmt(x)}" for k, x in v.items()) + "}"
    if isinstance(v, list):
        return "[" + ", ".join(f"{x:.4g}" for x in v) + "]"
    if v is None:
        return "-"
    return f"{v:.4g}"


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
                "nrmse": scores.per_log_nrmse[i], "rmse": scores.per_log_rmse[i]}
               for i, e in enumerate(entries)]
    sets = {"train_nrmse": scores.train_nrmse, "test_nrmse": scores.test_nrmse,
            "train_rmse": scores.train_rmse, "test_rmse": scores.test_rmse,
            "rmse_units": RMSE_UNITS}
    result = {"provenance": provenance(spec.raw, "identify --evaluate"), "plant": plant_path,
              "thrust_scale": scale, "mixer_delay": float(plant.mixer_delay),
              "motor_gain": float(plant.motor_gain),
              "flapping_moment": float(plant.flapping_moment), "arm": float(plant.arm),
              "kappa": float(plant.kappa), **sets, "per_log": per_log}
    if progress:
        print(f"evaluate {plant_path} on {spec.name}: train NRMSE {_fmt(sets['train_nrmse'])}; "
              f"test NRMSE {_fmt(sets['test_nrmse'])}")
    if out_dir:
        os.makedirs(out_dir, exist_ok=True)
        atomic_write(os.path.join(out_dir, "evaluate.json"), json.dumps(result, indent=2) + "\n")
    return result


def run_identify_file(path: str, out_dir: str | None = None, evaluate_plant: str | None = None,
                      progress: bool = True) -> dict:
    spec = load_identify(path)
    out_dir = out_dir or os.path.join("results", spec.name)
    if evaluate_plant:
        return evaluate(spec, evaluate_plant, out_dir, progress)
    return identify(spec, out_dir, progress)
