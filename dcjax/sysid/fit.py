"""The fit of the identification model to flight logs (docs/model.md §8).

1. the loss over a (mixer_delay × motor time constant) grid, in one batched call, at the
   thrust scale that matches the mean accelerometer (closed form);
2. Adam (optax) from the grid's best point, with reverse- or forward-mode gradients, on all
   training logs jointly;
3. the same fit on every log alone, vmapped over logs, for the per-log estimates and their
   spread (the `uncertainty`).

The model itself is `dcjax.sysid.shooting`; `dcjax identify` (`dcjax.commands.identify`)
reads the config, prints and writes the outputs.
"""

from __future__ import annotations

import dataclasses
import math
import os
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from dcjax.errors import DcjaxError
from dcjax.model.vehicle import GRAVITY, Vehicle, make_vehicle
from dcjax.sim import runner
from dcjax.sysid import shooting
from dcjax.sysid.flightlog import CHANNEL_WORDS, load_log

FREE = ("mixer_delay", "motor_gain", "thrust_scale", "inertia", "flapping_moment", "arm",
        "kappa", "drag_coeff")
# θ layout: the unconstrained coordinates each free parameter is optimised in (drag_coeff has
# none: it is fitted in closed form, `drag_estimate`).
WIDTH = {"mixer_delay": 1, "motor_gain": 1, "thrust_scale": 1, "inertia": 3,
         "flapping_moment": 1, "arm": 1, "kappa": 1, "drag_coeff": 0}
DELAY_UNIT = 0.01          # s: mixer_delay = θ · 10 ms
TAU_UNIT = 0.05            # s: 1/λ_η = 50 ms · e^θ
MOMENT_UNIT = 1e-4         # N·m/(m/s): flapping_moment = θ · 1e-4 (a Crazyflie's is ~3e-4)
MODES = ("reverse", "forward")
# "likelihood": Gaussian maximum likelihood with an unknown noise variance per channel, i.e. the
# mean over channels of log NRMSE² (the concentrated likelihood); each channel counts by how
# well the model can explain it. "nrmse": the plain mean of NRMSE², every channel equal.
LOSSES = ("likelihood", "nrmse")
GRID_BATCH = 8             # grid points evaluated together (memory ∝ this × the logs' length)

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


# ---- data ---------------------------------------------------------------------------------------

def _lacks(keys) -> str:
    return " and no ".join(CHANNEL_WORDS[k] for k in keys)


def read_logs(spec: IdentifySpec, entries) -> list:
    """Each entry's windows (DcjaxError naming the file if it cannot be used)."""
    return read_logs_noting_gaps(spec, entries)[0]


def read_logs_noting_gaps(spec: IdentifySpec, entries) -> tuple[list, list]:
    """Each entry's windows, and one sentence per log that lacks an optional channel saying
    what the fit then does without it, or whose onboard streams drop out (those rows are not
    used)."""
    out, notes = [], []
    for e in entries:
        log = load_log(e.path, spec.fmt, spec.columns, spec.acc_unit, start=e.start,
                       stop=e.stop)
        missing = log.missing()
        no_pose = [k for k in ("quat", "pos") if k in missing]
        for name, what in (("flapping_moment", "the moment"), ("drag_coeff", "the drag")):
            if name in spec.free and no_pose:
                raise DcjaxError(f"{name} cannot be fitted from {e.path!r}: {what} needs the "
                                 f"body velocity, and the log has no {_lacks(no_pose)}; drop "
                                 f"{name} from free")
        out.append(shooting.cut_windows(log, spec.windows, spec.motor_order, spec.cmap.vbat_ref))
        if log.dropout_s is not None:
            notes.append(f"{e.label}: its onboard streams drop out at {log.dropout_s:.2f} s "
                         f"(filled in by extrapolation, not logged); the rows from there on "
                         f"are not used.")
        if missing:
            notes.append(f"{e.label} has no {_lacks(missing)}"
                         + (f": its thrust is read at vbat_ref = {spec.cmap.vbat_ref:g} V, "
                            "without voltage compensation" if log.vbat is None else "")
                         + ("; windows start level and at rest (no flapping moment)"
                            if no_pose else "") + ".")
    return out, notes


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
                      "flapping_moment": [0.0], "arm": [0.0], "kappa": [0.0],
                      "drag_coeff": []}[f])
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
         "kappa": "m (rotor torque / thrust)", "drag_coeff": "N s/m (the force −c·v)"}


def drag_of(spec: IdentifySpec, data: shooting.LogWindows, idx) -> dict:
    """{"drag_coeff": c} of logs `idx` where drag_coeff is free, else {}."""
    if "drag_coeff" not in spec.free:
        return {}
    return {"drag_coeff": drag_estimate(data, idx, float(spec.vehicle.mass))["drag_coeff"]}


def drag_estimate(data: shooting.LogWindows, idx, mass: float) -> dict:
    """The linear drag c of f_A = −c·v (5.3) from stacked logs `idx`, in closed form.

    The thrust acts along the body z axis, so the accelerometer's body x and y read the other
    forces alone: a_xy = −(c/m)·v_b,xy + b, with b a constant per log and axis (the sensor's
    bias and the vehicle's trim). Least squares over every window start, one c for all the logs.
    Returns {"drag_coeff": c, "drag_r2": the share of the readings' variance (about each log's
    mean) the line explains}."""
    acc = np.asarray(data.acc_xy0)[list(idx)]
    vel = np.asarray(data.vel_b0)[list(idx), :, :2]
    real = np.asarray(data.mask)[list(idx)].max(axis=-1)[..., None]   # (logs, W, 1)
    count = np.maximum(real.sum(axis=1, keepdims=True), 1.0)
    centred = lambda x: (x - np.sum(real * x, axis=1, keepdims=True) / count) * real  # noqa: E731
    a, v = centred(acc), centred(vel)
    slope = float(np.sum(a * v) / np.sum(v * v))
    residual = a - slope * v
    return {"drag_coeff": -slope * mass,
            "drag_r2": float(1.0 - np.sum(residual * residual) / np.sum(a * a))}


# ---- the loss and the fit -----------------------------------------------------------------------

def make_programs(spec: IdentifySpec, steps_per_window: int):
    """Jitted (loss, sums, fit) for logs stacked on a leading axis. loss and fit nest in the
    grid and per-log programs, and XLA's options go on the outermost program only, so a
    top-level call of either should wrap it in `runner.jit` (as the joint fit does).

    loss(θ, data, norm, scale0): mean over the 4 channels of Σ r²/(n·var) (NRMSE²).
    fit(θ0, data, norm, scale0): Adam for spec.steps iterations → (θ, loss per iteration).
    """
    def sums(theta, data, scale0, beta=None):
        """Per log (sq, n, β); beta (L, 3): each log's bias given instead of profiled."""
        vehicle, scale, moment = unpack(spec, theta, scale0)

        def one(d, b):
            return shooting.residual_sums(vehicle, scale, spec.cmap, d, spec.windows,
                                          steps_per_window, moment, b)
        if beta is None:
            return jax.vmap(lambda d: one(d, None))(data)
        return jax.vmap(one)(data, beta)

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
    channel: per log (lists), over the train logs and over the test logs (None without any).

    bias: (L, 3) each log's profiled angular-acceleration bias β, rad/s². The loss fits β on
    every log it scores, test logs included (three numbers per test log), so
    test_nrmse_train_bias scores the test logs with the training logs' mean β instead."""

    per_log_nrmse: list
    train_nrmse: dict
    test_nrmse: dict | None
    per_log_rmse: list
    train_rmse: dict
    test_rmse: dict | None
    bias: np.ndarray
    test_nrmse_train_bias: dict | None


def score_logs(sums_fn, theta, data_all: shooting.LogWindows, scale0, n_train: int) -> Scores:
    """The `Scores` at θ of every stacked log and of the train and test sets, from one
    evaluation of all logs (two with test logs). The RMSE says what the NRMSE's normaliser
    hides: a set whose flights move less on an axis has a larger NRMSE for the same error."""
    sq, n, bias = (np.asarray(x) for x in sums_fn(jnp.asarray(theta), data_all, scale0))
    host = jax.tree.map(np.asarray, data_all)
    norm_of = lambda idx: logs_and_norm(host, idx)[1]  # noqa: E731
    rmse_of = lambda idx: _nrmse_of(sq, n, idx, np.ones(len(shooting.CHANNELS)))  # noqa: E731
    n_logs = sq.shape[0]
    train = list(range(n_train))
    test = list(range(n_train, n_logs))
    carried = None
    if test:
        mean_bias = np.tile(bias[:n_train].mean(axis=0), (n_logs, 1))
        sq_carried = np.asarray(sums_fn(jnp.asarray(theta), data_all, scale0,
                                        jnp.asarray(mean_bias))[0])
        carried = _nrmse_of(sq_carried, n, test, norm_of(test))
    return Scores(per_log_nrmse=[_nrmse_of(sq, n, [i], norm_of([i])) for i in range(n_logs)],
                  train_nrmse=_nrmse_of(sq, n, train, norm_of(train)),
                  test_nrmse=_nrmse_of(sq, n, test, norm_of(test)) if test else None,
                  per_log_rmse=[rmse_of([i]) for i in range(n_logs)],
                  train_rmse=rmse_of(train), test_rmse=rmse_of(test) if test else None,
                  bias=bias, test_nrmse_train_bias=carried)


def logs_and_norm(data_all: shooting.LogWindows, idx):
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
                  position_delay=float(v.position_delay),
                  drag_coeff=est.get("drag_coeff", float(v.drag_coeff)),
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
    return [estimates(spec, th, sc) | drag_of(spec, data, [i])
            for i, (th, sc) in enumerate(zip(per_theta, scales))]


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




class Fit(NamedTuple):
    """What `fit_logs` found: the logs, the grid's loss surface, the joint and per-log fits."""

    n_train: int                    # the first n_train logs are the training set
    windows: list                   # each log's LogWindows
    data: shooting.LogWindows       # all logs stacked (device arrays)
    steps_per_window: int
    scale0: float                   # hover thrust scale of the training logs
    grid_delay: np.ndarray          # the grid's (Δ_η, 1/λ_η) meshgrids, s
    grid_tau: np.ndarray
    surface: np.ndarray             # the training loss at each grid point
    theta: np.ndarray               # the joint fit's coordinates
    joint: dict                     # its estimates in SI (`estimates`)
    final_loss: float | None        # the joint loss after the last step (None with no steps)
    per_theta: np.ndarray           # each log fitted alone
    norms: np.ndarray               # each log's channel variances
    scales: np.ndarray              # each log's hover scale
    scores: Scores                  # NRMSE and RMSE of the joint fit, per log and per set


def _silent(_text):
    pass


def fit_logs(spec: IdentifySpec, train_w: list, test_w: list, say=_silent, lap=_silent) -> Fit:
    """The grid, the joint fit on the training logs and every log fitted alone.

    Args:
        train_w, test_w: each log's `shooting.LogWindows` (train fits, test only scores).
        say: called with one status line per stage.
        lap: called with each stage's name when it ends (the caller times them).
    """
    all_w = train_w + test_w
    steps_pw = max(shooting.window_steps(w) for w in all_w)
    stacked = shooting.stack_windows(all_w)
    data_all = jax.tree.map(jnp.asarray, stacked)
    n_train = len(train_w)
    data_train = jax.tree.map(lambda x: x[:n_train], data_all)
    host_train = jax.tree.map(np.asarray, data_train)
    norm_train = channel_variance(host_train)
    scale0 = hover_scale(spec, host_train)
    loss_fn, sums_fn, fit_fn, _ = make_programs(spec, steps_pw)
    lap("read_logs")
    say(f"identify {spec.name}: {n_train} train + {len(test_w)} test logs, "
        f"{int(np.asarray(stacked.mask).sum())} samples in {int(np.asarray(stacked.start).size)} "
        f"windows; free {list(spec.free)}")

    dd, tt, thetas = grid_thetas(spec)          # 1. the loss surface, one batched call
    surface = np.asarray(grid_program(loss_fn)(jnp.asarray(thetas), data_train, norm_train,
                                               scale0)).reshape(dd.shape)
    if not np.all(np.isfinite(surface)):
        raise DcjaxError("the loss is not finite on part of the grid: check the logs' units")
    best = np.unravel_index(np.argmin(surface), surface.shape)
    lap("grid")
    say(f"  grid {surface.size} points: best mixer_delay {dd[best] * 1e3:.1f} ms, "
        f"time constant {tt[best] * 1e3:.1f} ms, loss {surface[best]:.4f}")

    theta, history = runner.jit(fit_fn)(jnp.asarray(thetas[np.argmin(surface.ravel())]),
                                        data_train, norm_train, scale0)   # 2. the joint fit
    theta = np.asarray(theta)
    if not np.all(np.isfinite(theta)):
        raise DcjaxError("the fit diverged (non-finite parameters): lower fit.learning_rate")
    joint = estimates(spec, theta, scale0) | drag_of(spec, data_all, range(n_train))
    lap("joint_fit")
    say("  joint fit: " + ", ".join(f"{k} {fmt_estimate(v)}" for k, v in joint.items()))

    per_theta, norms, scales = fit_each(data_all, thetas, loss_fn, fit_fn, spec)   # 3. alone
    lap("per_log_fits")
    return Fit(n_train=n_train, windows=all_w, data=data_all, steps_per_window=steps_pw,
               scale0=scale0, grid_delay=dd, grid_tau=tt, surface=surface, theta=theta,
               joint=joint, final_loss=float(np.asarray(history)[-1]) if spec.steps else None,
               per_theta=per_theta, norms=norms, scales=scales,
               scores=score_logs(sums_fn, theta, data_all, scale0, n_train))


def fmt_estimate(v):
    """A status line's number: 4 significant digits, lists and dicts element by element."""
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k} {fmt_estimate(x)}" for k, x in v.items()) + "}"
    if isinstance(v, list):
        return "[" + ", ".join(f"{x:.4g}" for x in v) + "]"
    if v is None:
        return "-"
    return f"{v:.4g}"
