"""Re-flying logged flights with the vehicle's own firmware controller, and scoring the
prediction against what the vehicle did (docs/replay.md): each flight's setpoint as a held
`SetpointTrack` from its logged start, the controller's memory from the log's history, the
flights of one controller in one vmapped batch, the what-if on the plant and on the setpoint's
feed-forward, and the metrics, agreement checks and margins. `dcjax replay` (the command)
parses a config into a `ReplaySpec` and writes what this returns.
"""

from __future__ import annotations

import dataclasses
import math
import os

import jax
import jax.numpy as jnp
import numpy as np

from dcjax.model.trajectory import SetpointTrack
from dcjax.model.vehicle import Vehicle, scale_delays
from dcjax.sim import runner
from dcjax.sim.clock import SimConfig, capacities_for_all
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
from dcjax.sysid.replaylog import FEEDFORWARD_WINDOW_S, ReplayFlight, setpoint_feedforward

# What-if axes: each re-flies every flight with one plant change at each of its values.
WHATIF_AXES = {"position_delay": "s added to Δ_f", "mixer_delay": "s added to Δ_η",
               "delay_scale": "× Δ_f, Δ_η and 1/λ_η", "motor_time_constant": "s added to 1/λ_η"}
GROWTH = 1.10                # "grows by 10 %"
# A plant agrees with a re-flown flight when its prediction meets all four (docs/replay.md):
AGREE_RATIO = (0.90, 1.10)   # predicted / measured tracking RMSE
AGREE_LAG_S = 0.05           # |predicted − measured lag|
AGREE_ERROR_SHARE = 0.25     # replay error (prediction − flight) over the measured RMSE
AGREE_Z_OFFSET_M = 0.02      # |predicted − measured mean z − z_setpoint|
NOT_LOGGED = ("the Mellinger controller's commands are not in the log (its controller log "
              "group belongs to the PID cascade)")
MAX_LAG_S = 1.5              # the best time shift is searched over [0, MAX_LAG_S] s
LAG_STEP_S = 0.01


@dataclasses.dataclass(frozen=True)
class ReplaySpec:
    """A replay, as `dcjax.commands.replay.parse_replay` reads it from a config: the plant and
    its candidates, each controller's gains, the flights (`commands.config` log entries) with
    the controller of each, what the position loop flies on, and the what-if."""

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


def reflown_records(spec: ReplaySpec, controller: str, flights: list[ReplayFlight]) -> list:
    """The flights of one controller re-flown on `spec.vehicle`, with the what-if and the
    feed-forward the spec asks for: one record per flight (`flight_record`, plus
    `diverged_at_s`, `start_memory`, `whatif`, `feedforward`)."""
    config, ctrls, tracks, memories, metrics, trace = fly(spec, controller, flights)
    whatif = run_whatif(spec, flights, tracks, ctrls) if spec.whatif else [None] * len(flights)
    fed = (run_feedforward(spec, controller, flights, tracks, ctrls, config)
           if spec.feedforward else [None] * len(flights))
    records = []
    for i, f in enumerate(flights):
        one = jax.tree.map(lambda x, i=i: x[i], trace)
        record = flight_record(spec, f, ctrls[i], tracks[i], one, config)
        at = float(metrics.diverged_at[i])
        record["diverged_at_s"] = at if bool(metrics.diverged[i]) else None
        record["start_memory"] = memories[i]
        if whatif[i] is not None:
            record["whatif"] = whatif[i]
        if fed[i] is not None:
            record["feedforward"] = fed[i]
            if fed[i]["rmse_m"] is not None and record["diverged_at_s"] is None:
                fed[i]["accounts_for"] = 1.0 - fed[i]["rmse_m"] / record["predicted_rmse_m"]
        records.append(record)
    return records
