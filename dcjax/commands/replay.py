"""`dcjax replay`: re-fly logged flights with the vehicle's own firmware controller and compare
the prediction with what the vehicle did (docs/replay.md).

Each flight's logged setpoint becomes a `SetpointTrack` (held from sample to sample, as the
firmware holds a setpoint) that starts from the logged state; every flight is re-flown by its
firmware controller (`crazyflie_pid` or `crazyflie_mellinger`) on the config's plant, the
flights of each controller in one vmapped batch. Outputs: replay.json (one record per flight),
replay.md (a table) and one PNG per flight.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import os
import time
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from dcjax.commands.config import (
    parse_grid_axis,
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
    write_json,
)
from dcjax.commands.sizing import DEFAULT_MAX_MEMORY_GB, Size, check_size, forward_size
from dcjax.errors import DcjaxError, check_keys, show
from dcjax.model import crazyflie_mellinger as mel
from dcjax.model import crazyflie_pid as fw
from dcjax.model.trajectory import SetpointTrack
from dcjax.model.vehicle import Vehicle, scale_delays
from dcjax.sim import runner
from dcjax.sim.clock import SimConfig, capacities_for_all, check_precision
from dcjax.sim.closed_loop import stack
from dcjax.sim.firmware_trace import (
    at_samples,
    held,
    logged_mellinger_integrals,
    logged_position_loops,
    position_commands,
    sample_weights,
    simulated_pwm,
)
from dcjax.sim.validation import validate_crazyflie_mellinger, validate_crazyflie_pid
from dcjax.sysid.replaylog import (
    FEEDFORWARD_WINDOW_S,
    ReplayFlight,
    load_replay_flight,
    setpoint_feedforward,
)

TOP_KEYS = {"name", "vehicle", "plants", "controller", "gains", "format", "estimate", "logs",
            "whatif"}
# What the firmware's position loop flies on: the simulated state plus the logged onboard
# estimate's error ("logged", as the vehicle flew on its estimate), or the state itself ("none").
ESTIMATES = ("logged", "none")
# What-if axes: each re-flies every flight with one plant change at each of its values.
WHATIF_AXES = {"position_delay": "s added to Δ_f", "mixer_delay": "s added to Δ_η",
               "delay_scale": "× Δ_f, Δ_η and 1/λ_η", "motor_time_constant": "s added to 1/λ_η"}
GROWTH = 1.10                # "grows by 10 %"
# A plant agrees with a re-flown flight when its prediction meets all four (docs/replay.md):
AGREE_RATIO = (0.90, 1.10)   # predicted / measured tracking RMSE
AGREE_LAG_S = 0.05           # |predicted − measured lag|
AGREE_ERROR_SHARE = 0.25     # replay error (prediction − flight) over the measured RMSE
AGREE_Z_OFFSET_M = 0.02      # |predicted − measured mean z − z_setpoint|
# The firmware controllers a replay flies; "from_log": the one each log shows
# (`replaylog.logged_controller`).
CONTROLLERS = ("crazyflie_pid", "crazyflie_mellinger", "from_log")
NOT_LOGGED = ("the Mellinger controller's commands are not in the log (its controller log "
              "group belongs to the PID cascade)")
MAX_LAG_S = 1.5              # the best time shift is searched over [0, MAX_LAG_S] s
LAG_STEP_S = 0.01


@dataclasses.dataclass(frozen=True)
class ReplaySpec:
    name: str
    vehicle_label: str
    vehicle: Vehicle
    plants: tuple          # (label, Vehicle) of each candidate plant compared with `vehicle`
    gains: dict            # controller name → its gains (CrazyfliePid, CrazyflieMellinger)
    gains_source: str
    controller: str
    fmt: str
    estimate: str
    flights: tuple
    flight_controllers: tuple   # per flight: a CONTROLLERS name
    whatif: dict
    raw: dict
    feedforward: bool = False   # also re-fly each flight with its setpoint's feed-forward


def parse_gains(value, config_dir: str) -> tuple[dict, str]:
    """`gains`: absent (the firmware's defaults), a TOML file or a table of firmware-named
    parameters of either controller (posCtlPid.xKp, ..., ctrlMel.kp_xy, ...; docs/model.md):
    {controller name: its gains}, each with the parameters that name it."""
    if value is None:
        table, source = {}, "firmware defaults"
    elif isinstance(value, str):
        path = value if os.path.isabs(value) else os.path.join(config_dir, value)
        table, source = _flatten(read_toml(path, "gains file")), value
    elif isinstance(value, dict):
        table, source = _flatten(value), "the config's [gains] table"
    else:
        raise DcjaxError(f"gains must be a gains file path or a table of firmware parameters, "
                         f"got {show(value)}")
    bases = {"crazyflie_pid": fw.crazyflie_pid(jnp.float64),
             "crazyflie_mellinger": mel.crazyflie_mellinger(jnp.float64)}
    known = {name for base in bases.values() for name in type(base).parameters}
    unknown = [name for name in table if name not in known]
    if unknown:
        close = difflib.get_close_matches(unknown[0], known, n=1)
        hint = f"; did you mean {close[0]!r}?" if close else ""
        raise DcjaxError(f"unknown firmware parameter {unknown[0]!r} in gains{hint} (the "
                         f"names of crazyflie_pid and crazyflie_mellinger: docs/model.md)")
    gains = {name: fw.with_parameters(base, {k: v for k, v in table.items()
                                             if k in type(base).parameters})
             for name, base in bases.items()}
    return gains, source


def _flatten(table: dict, prefix: str = "") -> dict:
    """{"posCtlPid": {"xKp": 2}} and {"posCtlPid.xKp": 2} alike → {"posCtlPid.xKp": 2}."""
    out = {}
    for key, value in table.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            out.update(_flatten(value, name + "."))
        else:
            out[name] = value
    return out


def parse_replay(raw: dict, name: str = "replay", config_dir: str = ".") -> ReplaySpec:
    check_keys("replay config", raw, TOP_KEYS)
    label, vehicle = parse_vehicle("vehicle", raw.get("vehicle", "crazyflie"), config_dir,
                                   dtype=jnp.float64)
    controller = parse_controller("controller", raw.get("controller", "crazyflie_pid"))
    gains, source = parse_gains(raw.get("gains"), config_dir)
    validate_crazyflie_pid(gains["crazyflie_pid"], vehicle.position_hz)
    validate_crazyflie_mellinger(gains["crazyflie_mellinger"])
    fmt = raw.get("format", "nanobench")
    estimate = raw.get("estimate", "logged")
    if estimate not in ESTIMATES:
        raise DcjaxError(f"estimate must be one of {list(ESTIMATES)} (what the position loop flies "
                         f"on: the state plus the logged estimate's error, or the state), got "
                         f"{show(estimate)}")
    logs = raw.get("logs")
    if not isinstance(logs, dict) or "flights" not in logs:
        raise DcjaxError("replay config needs a [logs] table with flights = [...]")
    check_keys("[logs]", logs, {"flights"})
    entries = logs["flights"]
    if not isinstance(entries, list):
        raise DcjaxError(f"logs.flights must be a list of log paths or {{path, start, stop, "
                         f"controller}} tables, got {show(entries)}")
    per_flight = [parse_controller(f"logs.flights[{i}].controller", e["controller"])
                  if isinstance(e, dict) and "controller" in e else controller
                  for i, e in enumerate(entries)]
    flights = parse_log_entries("logs.flights", [
        {k: v for k, v in e.items() if k != "controller"} if isinstance(e, dict) else e
        for e in entries], config_dir)
    if not flights:
        raise DcjaxError("logs.flights is empty: give at least one flight log")
    plants = parse_plants(raw.get("plants", []), label, config_dir)
    whatif = raw.get("whatif", {})
    feedforward = False
    if isinstance(whatif, dict) and "feedforward" in whatif:
        whatif = dict(whatif)
        feedforward = whatif.pop("feedforward")
        if not isinstance(feedforward, bool):
            raise DcjaxError(f"whatif.feedforward must be true or false (re-fly each flight "
                             f"with its setpoint's velocity and acceleration sent as "
                             f"feed-forward), got {show(feedforward)}")
    return ReplaySpec(name=parse_name(raw, name), vehicle_label=label, vehicle=vehicle,
                      plants=plants, gains=gains, gains_source=source, controller=controller,
                      fmt=fmt,
                      estimate=estimate, flights=flights, flight_controllers=tuple(per_flight),
                      whatif=parse_whatif(whatif), feedforward=feedforward, raw=raw)


def parse_plants(value, label: str, config_dir: str) -> tuple:
    """`plants`: candidate plants (vehicle files or presets) each re-flies every flight beside
    `vehicle`, for their agreement and the spread of the margins: ((label, Vehicle), ...)."""
    if not isinstance(value, list):
        raise DcjaxError(f"plants must be a list of vehicle files or presets, got {show(value)}")
    out = []
    for k, entry in enumerate(value):
        name, plant = parse_vehicle(f"plants[{k}]", entry, config_dir, dtype=jnp.float64)
        if name == label or name in dict(out):
            raise DcjaxError(f"plants[{k}]: {name!r} is listed twice (the vehicle is a plant "
                             f"too)")
        out.append((name, plant))
    return tuple(out)


def parse_controller(where: str, value) -> str:
    if value not in CONTROLLERS:
        raise DcjaxError(f"{where} must be one of {list(CONTROLLERS)} (a replay flies the "
                         f"vehicle's own firmware controller; from_log: the one each log "
                         f"shows), got {show(value)}")
    return value


def parse_whatif(table) -> dict:
    """[whatif]: axes of WHATIF_AXES, each a list or {start, stop, num}; added delays and lags
    >= 0, a delay scale > 0."""
    if not isinstance(table, dict):
        raise DcjaxError(f"[whatif] must be a table of axes {sorted(WHATIF_AXES)} (and "
                         f"feedforward = true), got "
                         f"{show(table)}")
    check_keys("[whatif]", table, set(WHATIF_AXES) | {"feedforward"})
    axes = {}
    for axis, spec in table.items():
        values = parse_grid_axis(f"whatif.{axis}", spec)
        scale = axis == "delay_scale"
        if np.any(values <= 0) if scale else np.any(values < 0):
            raise DcjaxError(f"whatif.{axis} must be {'> 0' if scale else '>= 0'} "
                             f"({WHATIF_AXES[axis]}), got {values.tolist()}")
        axes[axis] = values
    return axes


def load_replay(path: str) -> ReplaySpec:
    return parse_replay(read_toml(path, "replay config"), config_name(path),
                        os.path.dirname(os.path.abspath(path)))


# ---- the batch ----------------------------------------------------------------------------------

def setpoint_track(flight: ReplayFlight, n: int, position_integral,
                   estimate: str) -> SetpointTrack:
    """The flight's setpoint from its segment's start (t = 0), padded to n samples by holding
    the last, its logged start state (Vicon pose and velocity, gyro rates; the position PIDs'
    integrals as `start_memories` finds them) and the estimate's error the loop flies on."""
    times = flight.t - flight.t[0]
    pad = n - times.shape[0]
    last = times[-1]
    times = np.concatenate([times, last + 1.0 + np.arange(pad)])
    edge = lambda x: edge_padded(x, n)  # noqa: E731
    return SetpointTrack(times=times, pos=edge(flight.setpoint), yaw=edge(flight.setpoint_yaw),
                         start_pos=flight.pos[0], start_vel=flight.vel[0],
                         start_quat=flight.quat[0], start_omega=flight.gyro[0],
                         stop=np.asarray(last),
                         start_position_integral=np.asarray(position_integral),
                         estimate_error=edge(estimate_error(flight, estimate)))


def estimate_error(flight: ReplayFlight, estimate: str) -> np.ndarray:
    """What the position loop's inputs get added, (N, 6): the logged onboard estimate's error
    (estimate − Vicon) in position and velocity with `estimate = "logged"`, zeros with
    "none"."""
    if estimate == "none":
        return np.zeros((flight.t.shape[0], 6))
    return np.concatenate([flight.estimate - flight.pos, flight.estimate_vel - flight.vel], -1)


# A replay more than this far from its setpoint has left the flight (a logged setpoint can
# jump by a metre, as where a circle starts, so the simulator's default 1 m is too tight).
DIVERGED_M = 5.0


def sim_config(vehicles: list[Vehicle], seconds: float) -> SimConfig:
    """float64, long enough for `seconds` in whole position ticks, delay lines for every
    vehicle."""
    hz = vehicles[0].position_hz
    ticks = math.ceil(seconds * hz - 1e-9) + 1
    return capacities_for_all(vehicles, SimConfig(duration=ticks / hz, dtype="float64",
                                                  divergence_bound=DIVERGED_M))


def whatif_vehicle(vehicle: Vehicle, axis: str, value: float) -> Vehicle:
    """The plant with one what-if change."""
    if axis == "position_delay":
        return dataclasses.replace(vehicle, position_delay=vehicle.position_delay + value)
    if axis == "mixer_delay":
        return dataclasses.replace(vehicle, mixer_delay=vehicle.mixer_delay + value)
    if axis == "delay_scale":
        return scale_delays(vehicle, value)
    return dataclasses.replace(vehicle, motor_gain=1.0 / (1.0 / vehicle.motor_gain + value))


def start_memories(spec: ReplaySpec, controller: str,
                   flights: list[ReplayFlight]) -> list[dict]:
    """Each controller's memory at each segment's start, recomputed from the log since its last
    reset. The PID cascade: its position loop flown on the logged estimate and setpoint
    (`firmware_trace.logged_position_loops`); its position integrals carry what the flight had
    built up before the segment (as a take-off's overshoot, still being worked off), and they
    count position error alone, so they carry over to any plant. The velocity integrators,
    which hold what the plant needs (its hover thrust, its trims), start at the plant's own
    hover instead. Also: how closely the recomputed loop matches the logged commands over the
    history, a check of the loop and of the reconstruction. The Mellinger controller: its
    position integrals (`firmware_trace.logged_mellinger_integrals`), its attitude integrals
    at 0 (the plant's own trim); its commands are not logged, so there is no such check."""
    untils = [f.t[0] for f in flights]
    histories = [f.history for f in flights]
    gains = spec.gains[controller]
    records = []
    if controller == "crazyflie_mellinger":
        integrals = logged_mellinger_integrals(gains, histories, untils,
                                               spec.vehicle.attitude_hz)
        for f, integral in zip(flights, integrals):
            records.append({"from_s": float(f.history.t[0]) if len(f.history.t) else untils[0],
                            "position_integral": [float(x) for x in integral],
                            "attitude_cmd_rmse_deg": None, "thrust_cmd_rmse": None,
                            "commands_not_logged": NOT_LOGGED})
        return records
    loops = logged_position_loops(gains, histories, untils, spec.vehicle.position_hz)
    for f, (state, ticks, commands) in zip(flights, loops):
        record = {"from_s": float(f.history.t[0]) if len(ticks) else float(f.t[0]),
                  "position_integral": [float(x) for x in np.asarray(state.pos.integ)],
                  "attitude_cmd_rmse_deg": None, "thrust_cmd_rmse": None}
        if len(ticks):
            logged = held(f.history.t, f.history.commands, ticks)
            record["attitude_cmd_rmse_deg"] = rms((commands[:, :2] - logged[:, :2]).ravel())
            record["thrust_cmd_rmse"] = rms(commands[:, 2] - logged[:, 2])
        records.append(record)
    return records


def flight_gains(spec: ReplaySpec, controller: str, flights: list[ReplayFlight]) -> list:
    """The controller's gains for each flight, flown at the flight's mean battery voltage."""
    return [dataclasses.replace(spec.gains[controller],
                                vbat=jnp.asarray(float(np.mean(f.vbat)))) for f in flights]


def fly(spec: ReplaySpec, controller: str, flights: list[ReplayFlight]):
    """The flights of one controller re-flown in one batch: (config, ctrls, tracks, memories,
    metrics, traces; NumPy)."""
    n = max(f.t.shape[0] for f in flights)
    ctrls = flight_gains(spec, controller, flights)
    memories = start_memories(spec, controller, flights)
    tracks = [setpoint_track(f, n, m["position_integral"], spec.estimate)
              for f, m in zip(flights, memories)]
    vehicles = [spec.vehicle] * len(flights)
    config = sim_config(vehicles, max(f.t[-1] - f.t[0] for f in flights))
    metrics, trace = runner.run_batch(stack(vehicles), stack(ctrls), stack(tracks), config,
                                      trace=True)
    return config, ctrls, tracks, memories, metrics, trace


def run_whatif(spec: ReplaySpec, flights: list[ReplayFlight], tracks, ctrls) -> list[dict]:
    """Every flight re-flown at every what-if point (one axis changed at a time) and unchanged,
    in one batch: per flight and axis, the tracking RMSE (the closed loop's, against the held
    setpoint over the segment) at each value, and the first value at which it grows by 10 %
    and at which the flight diverges (None: not on the grid)."""
    points = [(axis, float(v)) for axis, values in spec.whatif.items() for v in values]
    cases = [(None, 0.0)] + points
    vehicles = [spec.vehicle if axis is None else whatif_vehicle(spec.vehicle, axis, v)
                for axis, v in cases]
    config = sim_config(vehicles, max(f.t[-1] - f.t[0] for f in flights))
    n = len(cases)
    metrics = runner.run_batch(stack([v for _ in flights for v in vehicles]),
                               stack([c for c in ctrls for _ in range(n)]),
                               stack([tr for tr in tracks for _ in range(n)]), config)
    rmse = np.asarray(metrics.rmse).reshape(len(flights), n)
    diverged = np.asarray(metrics.diverged).reshape(len(flights), n)
    out = []
    for i in range(len(flights)):
        base = rmse[i, 0]
        record = {"unchanged_rmse_m": None if diverged[i, 0] else float(base), "axes": {}}
        for axis, values in spec.whatif.items():
            idx = [k + 1 for k, (a, _) in enumerate(points) if a == axis]
            r, d = rmse[i, idx], diverged[i, idx]
            grows = [float(v) for v, x, bad in zip(values, r, d)
                     if bad or (not diverged[i, 0] and x >= GROWTH * base)]
            record["axes"][axis] = {
                "unit": WHATIF_AXES[axis], "values": [float(v) for v in values],
                "rmse_m": [None if bad else float(x) for x, bad in zip(r, d)],
                "diverged": [bool(b) for b in d],
                "grows_10pct_at": grows[0] if grows else None,
                "diverges_at": next((float(v) for v, bad in zip(values, d) if bad), None)}
        out.append(record)
    return out


IGNORES_FEEDFORWARD = ("the PID cascade's position mode (modeAbs) ignores a setpoint's velocity "
                       "and acceleration: its position PIDs' output replaces the velocity "
                       "setpoint (position_controller_pid.c)")


def run_feedforward(spec: ReplaySpec, controller: str, flights: list[ReplayFlight], tracks,
                    ctrls, config: SimConfig) -> list[dict]:
    """Every flight re-flown with its setpoint's velocity and acceleration sent as
    feed-forward (`replaylog.setpoint_feedforward`), as a full-state setpoint would carry them:
    the predicted RMSE then (the share of the predicted RMSE the missing feed-forward accounts
    for is set beside it). The Mellinger controller uses them; the PID's position mode ignores
    them."""
    if controller != "crazyflie_mellinger":
        return [{"rmse_m": None, "accounts_for": None, "note": IGNORES_FEEDFORWARD}
                for _ in flights]
    fed = [dataclasses.replace(tr, feedforward=edge_padded(
        setpoint_feedforward(f.t, f.setpoint), tr.times.shape[0])) for f, tr in zip(flights, tracks)]
    metrics, positions = runner.run_batch(stack([spec.vehicle] * len(flights)), stack(ctrls),
                                          stack(fed), config, trace="positions")
    out = []
    for k, f in enumerate(flights):
        index, weight = sample_weights(config.dt, positions.shape[1], f.t - f.t[0])
        rmse = rms(at_samples(positions[k], index, weight) - f.setpoint)
        out.append({"rmse_m": None if bool(metrics.diverged[k]) else rmse,
                    "accounts_for": None,      # set beside the predicted RMSE
                    "note": "setpoint velocity and acceleration (a local quadratic fit over "
                            f"{FEEDFORWARD_WINDOW_S:g} s) sent as a full-state setpoint "
                            "carries them"})
    return out


def edge_padded(x: np.ndarray, n: int) -> np.ndarray:
    """x (N, ...) padded to n rows by holding the last."""
    return np.concatenate([x, np.repeat(x[-1:], n - x.shape[0], axis=0)])


# ---- the metrics --------------------------------------------------------------------------------

def rms(x) -> float:
    x = np.asarray(x)
    return float(np.sqrt(np.mean(np.sum(x * x, axis=-1) if x.ndim > 1 else x * x)))


def best_lag(t, setpoint, pos) -> float:
    """The time shift τ ∈ [0, MAX_LAG_S] of the setpoint that brings it closest to the
    position (RMS over the samples with t − τ inside the segment)."""
    lags = np.arange(0.0, MAX_LAG_S + 1e-9, LAG_STEP_S)
    errs = []
    for lag in lags:
        keep = t - lag >= t[0]
        errs.append(rms(pos[keep] - held(t, setpoint, t[keep] - lag)))
    return round(float(lags[int(np.argmin(errs))]), 6)


def flight_record(spec: ReplaySpec, flight: ReplayFlight, ctrl, track, trace,
                  config: SimConfig) -> dict:
    t = flight.t - flight.t[0]
    index, weight = sample_weights(config.dt, np.shape(trace.pos)[0], t)
    sim_pos = at_samples(np.asarray(trace.pos), index, weight)
    measured = rms(flight.pos - flight.setpoint)
    predicted = rms(sim_pos - flight.setpoint)
    pwm = simulated_pwm(spec.vehicle, ctrl, at_samples(np.asarray(trace.command), index,
                                                       weight))
    record = {
        "log": log_name(flight), "path": flight.path, "controller": flight.controller,
        "logged_controller": flight.logged_controller,
        "segment_s": list(flight.segment_s), "samples": len(t),
        "dropout_s": flight.dropout_s,
        "measured_rmse_m": measured, "predicted_rmse_m": predicted,
        "ratio": predicted / measured,
        "replay_error_m": rms(sim_pos - flight.pos),
        "measured_lag_s": best_lag(t, flight.setpoint, flight.pos),
        "predicted_lag_s": best_lag(t, flight.setpoint, sim_pos),
        "measured_z_offset_m": float(np.mean(flight.pos[:, 2] - flight.setpoint[:, 2])),
        "predicted_z_offset_m": float(np.mean(sim_pos[:, 2] - flight.setpoint[:, 2])),
        "pwm_nrmse": rms((pwm - flight.motors).ravel()) / float(np.std(flight.motors)),
        "attitude_cmd_rmse_deg": None, "thrust_cmd_nrmse": None, "thrust_cmd_mean": None,
        "vbat_mean_V": float(ctrl.vbat),
        "estimate_error_rms": {"position_m": rms(flight.estimate - flight.pos),
                               "velocity_mps": rms(flight.estimate_vel - flight.vel)},
        "excluded": None,
        "_plot": {"t": t, "setpoint": flight.setpoint, "measured": flight.pos,
                  "predicted": sim_pos},
    }
    if flight.controller == "crazyflie_mellinger":
        record["commands_not_logged"] = NOT_LOGGED
        return record
    tick_t, commands = position_commands(spec.vehicle, ctrl, track, trace, config)
    cmd = held(tick_t, commands, t)
    logged = flight.commands
    thrust_std = float(np.std(logged[:, 2]))
    record["attitude_cmd_rmse_deg"] = rms((cmd[:, :2] - logged[:, :2]).ravel())
    record["thrust_cmd_nrmse"] = rms(cmd[:, 2] - logged[:, 2]) / thrust_std if thrust_std else None
    record["thrust_cmd_mean"] = {"predicted": float(np.mean(cmd[:, 2])),
                                 "logged": float(np.mean(logged[:, 2]))}
    return record


def agreement(record: dict, diverged: bool) -> dict:
    """Whether a plant's prediction of a flight meets each agreement check (AGREE_*), and all."""
    if diverged:
        return {"ratio": False, "lag": False, "replay_error": False, "z_offset": False,
                "agrees": False}
    checks = {
        "ratio": AGREE_RATIO[0] <= record["ratio"] <= AGREE_RATIO[1],
        "lag": abs(record["predicted_lag_s"] - record["measured_lag_s"]) <= AGREE_LAG_S + 1e-9,
        "replay_error": record["replay_error_m"] <= AGREE_ERROR_SHARE * record["measured_rmse_m"],
        "z_offset": abs(record["predicted_z_offset_m"] - record["measured_z_offset_m"])
        <= AGREE_Z_OFFSET_M}
    return {**checks, "agrees": all(checks.values())}


def log_name(flight: ReplayFlight) -> str:
    return os.path.splitext(os.path.basename(flight.path))[0]


def excluded_record(flight: ReplayFlight) -> dict:
    return {"log": log_name(flight), "path": flight.path, "controller": flight.controller,
            "logged_controller": flight.logged_controller,
            "segment_s": list(flight.segment_s), "samples": len(flight.t),
            "dropout_s": flight.dropout_s,
            "measured_rmse_m": None, "predicted_rmse_m": None, "ratio": None,
            "replay_error_m": None, "measured_lag_s": None, "predicted_lag_s": None,
            "measured_z_offset_m": None, "predicted_z_offset_m": None,
            "pwm_nrmse": None, "attitude_cmd_rmse_deg": None, "thrust_cmd_nrmse": None,
            "diverged_at_s": None, "start_memory": None, "excluded": flight.excluded}


def plant_records(by_plant: dict) -> dict:
    """One flight under each plant: its metrics, agreement and what-if margins."""
    out = {}
    for label, r in by_plant.items():
        diverged = r["diverged_at_s"] is not None
        out[label] = {k: r[k] for k in ("ratio", "replay_error_m", "measured_lag_s",
                                        "predicted_lag_s", "predicted_rmse_m",
                                        "predicted_z_offset_m", "diverged_at_s")}
        out[label]["agreement"] = agreement(r, diverged)
        if "whatif" in r:
            out[label]["margins"] = {axis: {k: a[k] for k in ("grows_10pct_at", "diverges_at")}
                                     for axis, a in r["whatif"]["axes"].items()}
    return out


def plants_summary(records: list[dict], labels: list[str]) -> dict:
    """Per plant and controller: how many re-flown flights it agrees with, check by check, and
    whether it agrees with every flight of both controllers (`agrees_with_all`). `rank` orders
    the plants by one criterion (docs/replay.md): the most flights agreed with on all four
    checks, then the lower median replay error over the measured RMSE."""
    flown = [r for r in records if r["excluded"] is None]
    out = {}
    for label in labels:
        by_controller = {}
        for r in flown:
            a = r["plants"][label]["agreement"]
            c = by_controller.setdefault(r["controller"], {"flights": 0, **{k: 0 for k in a}})
            c["flights"] += 1
            for k, ok in a.items():
                c[k] += int(ok)
        shares = [r["plants"][label]["replay_error_m"] / r["measured_rmse_m"] for r in flown
                  if r["plants"][label]["diverged_at_s"] is None]
        agreed = sum(c["agrees"] for c in by_controller.values())
        out[label] = {"controllers": by_controller, "agrees_with": agreed,
                      "agrees_with_all": agreed == len(flown),
                      "median_replay_error_share": float(np.median(shares)) if shares else None}
    order = sorted(labels, key=lambda k: (-out[k]["agrees_with"],
                                          out[k]["median_replay_error_share"] or np.inf))
    for rank, label in enumerate(order, 1):
        out[label]["rank"] = rank
    return out


def margin_spread(record: dict) -> dict | None:
    """Per what-if axis, the min and max over the plants that agree with this flight (all four
    checks, `agreement`) of where its RMSE grows by 10 % and where it diverges; `off_grid`
    counts the plants whose value lies beyond the grid (then `max` is None). None when no plant
    agrees with the flight: its margin is backed by none."""
    agreeing = [k for k, p in record["plants"].items() if p["agreement"]["agrees"]]
    if not agreeing:
        return None
    out = {"plants": agreeing}
    for axis in record["whatif"]["axes"]:
        for key in ("grows_10pct_at", "diverges_at"):
            values = [record["plants"][k]["margins"][axis][key] for k in agreeing]
            known = [v for v in values if v is not None]
            out.setdefault(axis, {})[key] = {
                "min": min(known) if known else None,
                "max": max(known) if len(known) == len(values) else None,
                "off_grid": len(values) - len(known)}
    return out


# ---- outputs ------------------------------------------------------------------------------------

COLUMNS = [("log", "flight", "{}"), ("controller", "controller", "{}"),
           ("measured_rmse_m", "measured RMSE (m)", "{:.3f}"),
           ("predicted_rmse_m", "predicted RMSE (m)", "{:.3f}"), ("ratio", "ratio", "{:.2f}"),
           ("replay_error_m", "replay error (m)", "{:.3f}"),
           ("measured_lag_s", "measured lag (s)", "{:.2f}"),
           ("predicted_lag_s", "predicted lag (s)", "{:.2f}"),
           ("measured_z_offset_m", "measured z offset (m)", "{:+.3f}"),
           ("predicted_z_offset_m", "predicted z offset (m)", "{:+.3f}"),
           ("pwm_nrmse", "PWM NRMSE", "{:.2f}"),
           ("attitude_cmd_rmse_deg", "roll/pitch cmd RMSE (°)", "{:.2f}"),
           ("thrust_cmd_nrmse", "thrust cmd NRMSE", "{:.2f}")]


def replay_table(records: list[dict]) -> str:
    head = "| " + " | ".join(h for _, h, _ in COLUMNS) + " |"
    rule = "|" + "---|" * len(COLUMNS)
    rows = []
    for r in records:
        if r["excluded"]:
            rows.append(f"| {r['log']} | excluded: {r['excluded']} |" + " |" * (len(COLUMNS) - 2))
            continue
        cells = ["—" if r[k] is None else f.format(r[k]) for k, _, f in COLUMNS]
        if r["diverged_at_s"] is not None:
            cells[0] += f" (diverged at {r['diverged_at_s']:.1f} s)"
        rows.append("| " + " | ".join(cells) + " |")
    return "\n".join([head, rule, *rows]) + "\n"


def whatif_table(records: list[dict], axes: dict) -> str:
    """Per flight and what-if axis: the first value at which the RMSE grows by 10 % and at
    which the flight diverges ('—': not on the grid)."""
    lines = ["| flight | axis | values | RMSE grows 10 % at | diverges at |", "|---|---|---|---|---|"]
    fmt = lambda v: "—" if v is None else f"{v:g}"  # noqa: E731
    for r in records:
        if "whatif" not in r:
            continue
        for axis, a in r["whatif"]["axes"].items():
            lines.append(f"| {r['log']} | {axis} ({a['unit']}) | "
                         f"{', '.join(f'{v:g}' for v in a['values'])} | "
                         f"{fmt(a['grows_10pct_at'])} | {fmt(a['diverges_at'])} |")
    return "\n".join(lines) + "\n"


def feedforward_table(records: list[dict]) -> str:
    """Per flight: the measured and predicted RMSE, the predicted RMSE with the setpoint's
    feed-forward, and the share of the predicted RMSE the missing feed-forward accounts for."""
    lines = ["| flight | controller | measured RMSE (m) | predicted (m) | with feed-forward (m) | "
             "missing feed-forward accounts for |", "|---|---|---|---|---|---|"]
    for r in records:
        ff = r.get("feedforward")
        if r["excluded"] or ff is None:
            continue
        if ff["rmse_m"] is None:
            cells = ("ignored by its position mode" if r["controller"] == "crazyflie_pid"
                     else "diverged", "—")
        else:
            cells = (f"{ff['rmse_m']:.3f}", "—" if ff["accounts_for"] is None
                     else f"{ff['accounts_for'] * 100:.0f} %")
        lines.append(f"| {r['log']} | {r['controller']} | {r['measured_rmse_m']:.3f} | "
                     f"{r['predicted_rmse_m']:.3f} | {cells[0]} | {cells[1]} |")
    return "\n".join(lines) + "\n"


def plants_table(summary: dict) -> str:
    """Per plant and controller, how many flights meet each agreement check and all four."""
    lines = ["| rank | plant | controller | flights | ratio | lag | replay error | z offset | "
             "all four | median replay error / measured |", "|---" * 10 + "|"]
    for label, p in sorted(summary.items(), key=lambda kv: kv[1]["rank"]):
        share = p["median_replay_error_share"]
        for controller, c in p["controllers"].items():
            lines.append(f"| {p['rank']} | {label} | {controller} | {c['flights']} | "
                         f"{c['ratio']} | {c['lag']} | {c['replay_error']} | {c['z_offset']} | "
                         f"{c['agrees']} | " + ("—" if share is None else f"{share:.3f}") + " |")
    return "\n".join(lines) + "\n"


def spread_table(records: list[dict]) -> str:
    """Per flight and what-if axis, the margins' min–max over the plants that agree with the
    flight ('>' the grid's last value where a plant's is beyond it)."""
    lines = ["| flight | plants that agree | axis | RMSE grows 10 % at | diverges at |",
             "|---|---|---|---|---|"]

    def span(d, last):
        low = f">{last:g}" if d["min"] is None else f"{d['min']:g}"
        high = f">{last:g}" if d["max"] is None else f"{d['max']:g}"
        return low if low == high else f"{low} – {high}"

    for r in records:
        if r.get("excluded") or "margin_spread" not in r:
            continue
        m = r["margin_spread"]
        if m is None:
            lines.append(f"| {r['log']} | none | — | — | — |")
            continue
        for axis, a in r["whatif"]["axes"].items():
            last = a["values"][-1]
            lines.append(f"| {r['log']} | {len(m['plants'])} | {axis} | "
                         f"{span(m[axis]['grows_10pct_at'], last)} | "
                         f"{span(m[axis]['diverges_at'], last)} |")
    return "\n".join(lines) + "\n"


def plot_flight(record: dict, out_file: str):
    """Top view, height and position errors of one replayed flight against its log."""
    from dcjax.commands.outputs import pyplot, save_figure

    plt = pyplot()
    p = record["_plot"]
    fig, (top, height, err) = plt.subplots(1, 3, figsize=(16, 5),
                                           gridspec_kw={"width_ratios": [1.0, 1.2, 1.2]})
    styles = (("setpoint", "setpoint", dict(color="0.6", lw=1.0)),
              ("measured", "measured (Vicon)", dict(color="C0", lw=1.2)),
              ("predicted", "predicted (replay)", dict(color="C1", lw=1.2, ls="--")))
    for key, label, style in styles:
        top.plot(p[key][:, 0], p[key][:, 1], label=label, **style)
        height.plot(p["t"], p[key][:, 2], label=label, **style)
    top.set_aspect("equal")
    top.set_xlabel("x (m)")
    top.set_ylabel("y (m)")
    top.legend(loc="upper right", fontsize=8)
    top.set_title(f"{record['log']} ({record['controller']}): top view")
    height.set_xlabel("time in the segment (s)")
    height.set_ylabel("z (m)")
    height.set_title(f"height: mean z − setpoint {record['measured_z_offset_m']:+.3f} m "
                     f"measured, {record['predicted_z_offset_m']:+.3f} m predicted", fontsize=9)
    height.grid(alpha=0.3)
    err.plot(p["t"], np.linalg.norm(p["measured"] - p["setpoint"], axis=1), color="C0",
             label=f"measured − setpoint (RMSE {record['measured_rmse_m']:.3f} m)")
    err.plot(p["t"], np.linalg.norm(p["predicted"] - p["setpoint"], axis=1), color="C1",
             label=f"predicted − setpoint (RMSE {record['predicted_rmse_m']:.3f} m)")
    err.plot(p["t"], np.linalg.norm(p["predicted"] - p["measured"], axis=1), color="C2", lw=0.8,
             label=f"predicted − measured (RMSE {record['replay_error_m']:.3f} m)")
    err.set_xlabel("time in the segment (s)")
    err.set_ylabel("position error (m)")
    err.grid(alpha=0.3)
    err.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    save_figure(fig, out_file, dpi=110)
    plt.close(fig)


def replay_size(spec: ReplaySpec, flights: list[ReplayFlight]) -> Size:
    """The replay's rollouts (a traced one per flight, another with the feed-forward, and a
    forward one per flight and what-if point) and their memory, counted before anything is
    flown (each candidate plant re-flies the same batches after the last: the peak memory is
    one plant's)."""
    seconds = max(f.t[-1] - f.t[0] for f in flights)
    steps = int(round(seconds / SimConfig().dt)) + 1
    n = len(flights)
    points = 1 + sum(len(v) for v in spec.whatif.values()) if spec.whatif else 0
    size = forward_size(n, n, "float64", trace_steps=steps)
    if spec.feedforward:                 # re-flown once more, keeping the positions
        size = size + forward_size(n, n, "float64", trace_steps=steps)
    return size + forward_size(n * points, n * points, "float64") if points else size


def replay(spec: ReplaySpec, out_dir: str | None, progress: bool = True,
           max_memory_gb: float = DEFAULT_MAX_MEMORY_GB) -> dict:
    """Re-fly every flight (`replay_flights`); write replay.json, replay.md and the plots when
    out_dir. Returns replay.json's record."""
    result, ordered = replay_flights(spec, progress, max_memory_gb)
    if out_dir:
        with replaced_folder(out_dir) as stage:
            write_outputs(spec, result, ordered, stage)
        Progress(progress).say(f"  wrote {out_dir}/replay.json, replay.md and "
                               f"{sum(not r['excluded'] for r in ordered)} plots")
    return result


def replay_flights(spec: ReplaySpec, progress: bool = True,
                   max_memory_gb: float = DEFAULT_MAX_MEMORY_GB) -> tuple[dict, list]:
    """Re-fly every flight, writing nothing: (replay.json's record, the per-flight records with
    their plot data). A flight that cannot be re-flown is excluded with its reason (in its
    record, and as a warning); the replay fails only when no flight is left."""
    check_precision("float64")           # replay runs in float64, as identify
    say = Progress(progress).say
    started = time.perf_counter()
    flights = [load_replay_flight(e.path, spec.fmt, e.start, e.stop, c)
               for e, c in zip(spec.flights, spec.flight_controllers)]
    flown = [f for f in flights if f.excluded is None]
    if not flown:
        raise DcjaxError(f"no flight of the replay {spec.name!r} can be re-flown: "
                         + "; ".join(f"{log_name(f)}: {f.excluded}" for f in flights))
    for f in flights:
        if f.excluded is not None:
            warnings.warn(f"{log_name(f)}: excluded: {f.excluded}", stacklevel=2)
    check_size(f"the replay {spec.name!r}", replay_size(spec, flown), max_memory_gb)
    groups: dict[str, list] = {}
    for f in flown:
        groups.setdefault(f.controller, []).append(f)
    say(f"replay {spec.name}: {len(flown)} of {len(flights)} flights on {spec.vehicle_label} "
        f"with " + " and ".join(f"{name} ({len(g)})" for name, g in groups.items())
        + f" ({spec.gains_source}), flying on "
        + ("the logged estimate" if spec.estimate == "logged" else "the simulated state"))
    records, per_plant = {}, {}
    plants = ((spec.vehicle_label, spec.vehicle),) + spec.plants
    for controller, group in groups.items():
        for label, plant in plants:
            on = dataclasses.replace(spec, vehicle=plant)
            config, ctrls, tracks, memories, metrics, trace = fly(on, controller, group)
            whatif = run_whatif(on, group, tracks, ctrls) if spec.whatif else [None] * len(group)
            fed = (run_feedforward(on, controller, group, tracks, ctrls, config)
                   if spec.feedforward else [None] * len(group))
            for i, f in enumerate(group):
                one = jax.tree.map(lambda x, i=i: x[i], trace)
                record = flight_record(on, f, ctrls[i], tracks[i], one, config)
                at = float(metrics.diverged_at[i])
                record["diverged_at_s"] = at if bool(metrics.diverged[i]) else None
                record["start_memory"] = memories[i]
                if whatif[i] is not None:
                    record["whatif"] = whatif[i]
                if fed[i] is not None:
                    record["feedforward"] = fed[i]
                    if fed[i]["rmse_m"] is not None and record["diverged_at_s"] is None:
                        fed[i]["accounts_for"] = 1.0 - fed[i]["rmse_m"] / record[
                            "predicted_rmse_m"]
                per_plant.setdefault(f.path, {})[label] = record
            del trace
        for f in group:
            records[f.path] = per_plant[f.path][spec.vehicle_label]
            if spec.plants:
                records[f.path]["plants"] = plant_records(per_plant[f.path])
    ordered = [records[f.path] if f.excluded is None else excluded_record(f) for f in flights]
    seconds = time.perf_counter() - started
    for r in ordered:
        if r["excluded"]:
            say(f"  {r['log']}: excluded ({r['excluded']})")
        elif r["diverged_at_s"] is not None:
            say(f"  {r['log']}: the replay diverged at {r['diverged_at_s']:.1f} s (measured "
                f"{r['measured_rmse_m']:.3f} m)")
        else:
            say(f"  {r['log']}: measured {r['measured_rmse_m']:.3f} m, predicted "
                f"{r['predicted_rmse_m']:.3f} m (ratio {r['ratio']:.2f}), replay error "
                f"{r['replay_error_m']:.3f} m, lag {r['measured_lag_s']:.2f} / "
                f"{r['predicted_lag_s']:.2f} s, z offset {r['measured_z_offset_m']:+.3f} / "
                f"{r['predicted_z_offset_m']:+.3f} m")
    result = {"provenance": provenance(spec.raw, "replay"), "name": spec.name,
              "vehicle": spec.vehicle_label, "controller": spec.controller,
              "gains": spec.gains_source, "estimate": spec.estimate, "seconds": seconds,
              "flights": [{k: v for k, v in r.items() if k != "_plot"} for r in ordered]}
    if spec.plants:
        result["plants"] = plants_summary(ordered, [label for label, _ in plants])
        for r in result["flights"]:
            if r["excluded"] is None and spec.whatif:
                r["margin_spread"] = margin_spread(r)
    return result, ordered


def write_outputs(spec: ReplaySpec, result: dict, ordered: list[dict], out_dir: str) -> None:
    """replay.json, replay.md and a plot per re-flown flight."""
    write_json(os.path.join(out_dir, "replay.json"), result)
    text = f"# replay {spec.name}: {spec.vehicle_label}\n\n" + replay_table(ordered)
    if spec.whatif:
        text += "\n## What if\n\n" + whatif_table(ordered, spec.whatif)
    if spec.feedforward:
        text += "\n## With the setpoint's feed-forward\n\n" + feedforward_table(ordered)
    if spec.plants:
        text += "\n## Plants\n\n" + plants_table(result["plants"])
        if spec.whatif:
            text += ("\n## Margins over the plants that agree with each flight\n\n"
                     + spread_table(result["flights"]))
    atomic_write(os.path.join(out_dir, "replay.md"), text)
    for r in ordered:
        if not r["excluded"]:
            plot_flight(r, os.path.join(out_dir, f"{r['log']}.png"))


def run_replay_file(path: str, out_dir: str | None = None, progress: bool = True,
                    max_memory_gb: float = DEFAULT_MAX_MEMORY_GB) -> dict:
    spec = load_replay(path)
    out_dir = writable_folder(out_dir or os.path.join("results", spec.name))
    return replay(spec, out_dir, progress, max_memory_gb)
