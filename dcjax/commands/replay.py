"""`dcjax replay`: re-fly logged flights with the vehicle's own firmware controller and compare
the prediction with what the vehicle did (docs/replay.md).

The command's part: the config parsed into a `dcjax.sysid.replay.ReplaySpec`, the flights
loaded (those that cannot be re-flown excluded with a warning), their size checked, each
controller's flights re-flown on every plant (`dcjax.sysid.replay.reflown_records`), and the
outputs: replay.json (one record per flight), replay.md (the tables) and one PNG per flight.
"""

from __future__ import annotations

import dataclasses
import difflib
import os
import time
import warnings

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
from dcjax.sim.clock import SimConfig, check_precision
from dcjax.sim.validation import validate_crazyflie_mellinger, validate_crazyflie_pid
from dcjax.sysid.replay import (
    WHATIF_AXES,
    ReplaySpec,
    excluded_record,
    log_name,
    margin_spread,
    plant_records,
    plants_summary,
    reflown_records,
)
from dcjax.sysid.replaylog import ReplayFlight, load_replay_flight

TOP_KEYS = {"name", "vehicle", "plants", "controller", "gains", "format", "estimate", "logs",
            "whatif"}
# What the firmware's position loop flies on: the simulated state plus the logged onboard
# estimate's error ("logged", as the vehicle flew on its estimate), or the state itself ("none").
ESTIMATES = ("logged", "none")
# The firmware controllers a replay flies; "from_log": the one each log shows
# (`replaylog.logged_controller`).
CONTROLLERS = ("crazyflie_pid", "crazyflie_mellinger", "from_log")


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
            for f, record in zip(group, reflown_records(dataclasses.replace(spec, vehicle=plant),
                                                        controller, group)):
                per_plant.setdefault(f.path, {})[label] = record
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
