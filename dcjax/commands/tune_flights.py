"""`dcjax tune` with a replay objective: a real vehicle's own firmware gains and the chapter's
compensation stages, tuned through its replayed flights within a delay margin (docs/tune.md).

A config names a replay config (the flights, the plant and its candidate plants, the gains the
vehicle flew), the controller whose flights it tunes, the flights it trains on (the rest are
held out), the free parameters by their firmware names with their bounds, and the margin floor:

- Objective: the mean predicted tracking RMSE over the training flights and the plants, the
  replay's own `predicted_rmse_m` (the re-flown position at the log's samples against its
  setpoint); at the flown gains it is the replay's number.
- Constraint: on every training flight and plant the RMSE grows by at most `growth` (10 %)
  when `mixer_delay` seconds are added to Δ_η, the replay's what-if metric, flown in the same
  batch as the objective. It enters the loss as a quadratic penalty; the result is the best
  iterate that meets it on every training flight and plant.
- Gradients by forward mode (`jax.jvp` over the few free parameters), so memory stays that of
  a forward batch.
- Adam on θ = (value − low)/(high − low), projected onto [0, 1] after every step, so a
  parameter can start at a bound (a lead of 0, the firmware as it is) and leave it.

Outputs: tune.json (gains, per-flight default and tuned RMSE and margins, per plant), gains.toml
(read by `dcjax replay` as `gains`), set_parameters.py (the cflib lines), tune.md, front.png.
These are predictions from replayed flights, not flown results.
"""

from __future__ import annotations

import math
import os
import time

import jax.numpy as jnp
import numpy as np

from dcjax.commands.config import parse_grid_axis, parse_int, parse_name
from dcjax.commands.outputs import (
    Progress,
    atomic_write,
    config_name,
    provenance,
    pyplot,
    read_toml,
    save_figure,
    write_json,
)
from dcjax.commands.replay import load_replay
from dcjax.commands.sizing import (
    DEFAULT_MAX_MEMORY_GB,
    Size,
    check_size,
    forward_size,
    gradient_size,
)
from dcjax.errors import DcjaxError, check_keys, check_number, show
from dcjax.model import crazyflie_mellinger as mel
from dcjax.model import crazyflie_pid as fw
from dcjax.sim import runner
from dcjax.sim.clock import SimConfig, check_precision
from dcjax.sysid.flight_tune import (
    FlightTuneSpec,
    all_values,
    batch_args,
    compile_step,
    encode,
    make_batch,
    mean_worst_rmse,
    meets,
    optimise,
    parameter_value,
    plants_of,
    score,
    tune_flights,
    with_mixer_delay,
    worst_margin,
)
from dcjax.sysid.replay import GROWTH, ReplaySpec, sim_config

TOP_KEYS = {"name", "description", "replay", "controller", "train", "free", "margin",
            "optimizer"}
MARGIN_KEYS = {"mixer_delay", "growth", "grid", "front"}
CONTROLLERS = ("crazyflie_pid", "crazyflie_mellinger")
# The vehicle's values, not gains (`check_bounds` holds the firmware's limits on the others).
NOT_TUNABLE = ("vbat", "battery_compensation", "ctrlMel.mass", "ctrlMel.massThrust")


# ---- the config ---------------------------------------------------------------------------------

OPTIMIZER_DEFAULTS = {"learning_rate": 0.05, "iterations": 30, "clip_norm": 1.0}


def parse_flight_tune(raw: dict, name: str = "tune", config_dir: str = ".") -> FlightTuneSpec:
    """Validate a replay-objective tune config (a dict as read from TOML). Raises DcjaxError."""
    check_keys("the tune config", raw, TOP_KEYS,
               sections={"optimizer": set(OPTIMIZER_DEFAULTS), "margin": MARGIN_KEYS})
    path = raw["replay"]
    if not isinstance(path, str):
        raise DcjaxError(f"replay must be the path of a replay config, got {show(path)}")
    path = path if os.path.isabs(path) else os.path.join(config_dir, path)
    replay = load_replay(path)
    controller = raw.get("controller", "crazyflie_pid")
    if controller not in CONTROLLERS:
        raise DcjaxError(f"controller must be one of {list(CONTROLLERS)} (the firmware "
                         f"controller whose flights are tuned), got {show(controller)}")
    train = raw.get("train")
    if (not isinstance(train, list) or not train
            or not all(isinstance(p, str) for p in train)):
        raise DcjaxError(f"train must be a non-empty list of flight log names or shell patterns "
                         f"(e.g. [\"B2_circle_*\"]; the other flights are held out), got "
                         f"{show(train)}")
    free, ties, bounds = parse_free(raw.get("free"), controller, replay)
    margin = raw.get("margin", {})
    if not isinstance(margin, dict):
        raise DcjaxError(f"[margin] must be a table, got {show(margin)}")
    check_keys("[margin]", margin, MARGIN_KEYS)
    floor = check_number("margin.mixer_delay", margin.get("mixer_delay", 0.02))
    if not 0 < floor <= 0.2:
        raise DcjaxError(f"margin.mixer_delay must lie in (0, 0.2] s (the Δ_η added at which the "
                         f"RMSE may grow by at most margin.growth), got {floor:g}")
    growth = check_number("margin.growth", margin.get("growth", GROWTH))
    if not 1.0 < growth <= 3.0:
        raise DcjaxError(f"margin.growth must lie in (1, 3] (the RMSE's allowed growth factor), "
                         f"got {growth:g}")
    grid = parse_grid_axis("margin.grid", margin.get("grid", {"start": 0.0, "stop": 0.06,
                                                             "num": 13}))
    if grid[0] != 0.0 or np.any(np.diff(grid) <= 0):
        raise DcjaxError(f"margin.grid must start at 0 and increase (s added to Δ_η), got "
                         f"{grid.tolist()}")
    front = margin.get("front", [])
    if not isinstance(front, list):
        raise DcjaxError(f"margin.front must be a list of floors (s), got {show(front)}")
    front = tuple(check_number(f"margin.front[{i}]", v, positive=True)
                  for i, v in enumerate(front))
    opt = dict(OPTIMIZER_DEFAULTS)
    opt_raw = raw.get("optimizer", {})
    check_keys("[optimizer]", opt_raw, opt)
    opt.update(opt_raw)
    check_number("optimizer.learning_rate", opt["learning_rate"], positive=True)
    check_number("optimizer.clip_norm", opt["clip_norm"], positive=True)
    parse_int("optimizer.iterations", opt["iterations"], minimum=1)
    return FlightTuneSpec(name=parse_name(raw, name), replay=replay, replay_path=path,
                          controller=controller, train=tuple(train), free=free, ties=ties,
                          bounds=bounds, floor_s=floor, growth=growth, grid=grid, front=front,
                          optimizer=opt, raw=raw)


def parse_free(table, controller: str, replay: ReplaySpec) -> tuple[tuple, dict, dict]:
    """[free]: firmware parameter = [low, high], or = the name of another free parameter whose
    value it shares. Bounds inside the firmware's limits (`check_bounds`), around the flown
    value."""
    if not isinstance(table, dict) or not table:
        raise DcjaxError(f"[free] must be a table of firmware parameters, each [low, high] or "
                         f"the name of another, got {show(table)}")
    base = replay.gains[controller]
    known = type(base).parameters
    free, ties, bounds = [], {}, {}
    for pname, value in table.items():
        fw.check_parameter_name(type(base), pname, "free: ")
        if pname in NOT_TUNABLE:
            raise DcjaxError(f"free: {pname!r} is the vehicle's, not a gain to tune (tunable: "
                             f"gains, limits and the delayComp leads)")
        if isinstance(value, str):
            ties[pname] = value
            continue
        if (not isinstance(value, list) or len(value) != 2
                or not all(isinstance(v, (int, float)) and not isinstance(v, bool)
                           for v in value)):
            raise DcjaxError(f"free.{pname} must be [low, high] or the name of another free "
                             f"parameter, got {show(value)}")
        low, high = (float(v) for v in value)
        check_bounds(pname, low, high, known[pname][0])
        flown = parameter_value(base, pname)
        if not low <= flown <= high:
            raise DcjaxError(f"free.{pname} = [{low:g}, {high:g}] must contain the flown value "
                             f"{flown:g} (the tune starts there)")
        free.append(pname)
        bounds[pname] = (low, high)
    for pname, other in ties.items():
        if other not in bounds:
            raise DcjaxError(f"free.{pname} = {other!r}: a shared value must name a free "
                             f"parameter with bounds, one of {sorted(bounds)}")
    if not free:
        raise DcjaxError("[free] has no parameter with bounds [low, high]")
    return tuple(free), ties, bounds


def check_bounds(pname: str, low: float, high: float, field: str) -> None:
    """The firmware's limits on a parameter's bounds: every value >= 0; a lead at most
    validation.MAX_LEAD_S; thrust counts at most 65535; low < high."""
    from dcjax.sim.validation import MAX_LEAD_S

    if not (math.isfinite(low) and math.isfinite(high) and low < high):
        raise DcjaxError(f"free.{pname} = [{low:g}, {high:g}]: need finite low < high")
    if low < 0:
        raise DcjaxError(f"free.{pname} = [{low:g}, {high:g}]: the firmware's {pname} must be "
                         f">= 0 (a negative gain, limit or time constant is not a controller)")
    limit = (MAX_LEAD_S if field in ("position_lead", "mixer_lead")
             else fw.UINT16_MAX if field in ("thrust_base", "thrust_min") else math.inf)
    if high > limit:
        raise DcjaxError(f"free.{pname} = [{low:g}, {high:g}]: must lie within [0, {limit:g}]")


def load_flight_tune(path: str) -> FlightTuneSpec:
    return parse_flight_tune(read_toml(path, "tune"), name=config_name(path),
                             config_dir=os.path.dirname(os.path.abspath(path)))


def is_flight_tune(raw: dict) -> bool:
    """Whether a tune config tunes a real vehicle through its replayed flights."""
    return "replay" in raw


# ---- the tune -----------------------------------------------------------------------------------

def tune_vehicle(spec: FlightTuneSpec, progress: bool = True, devices=None,
                 max_memory_gb: float = DEFAULT_MAX_MEMORY_GB) -> dict:
    """Tune the free parameters on the training flights within the margin floor, robust over
    the replay config's plants; score the flown and the tuned values on every flight and plant;
    re-solve at each `front` floor. Returns tune.json's record (writes nothing)."""
    check_precision("float64")
    out = Progress(progress)
    started = time.perf_counter()
    flights = tune_flights(spec)
    plants = plants_of(spec.replay)
    train = [f for f in flights if f.split == "train"]
    floors = sorted({spec.floor_s, *spec.front})
    grid = np.unique(np.concatenate([spec.grid, floors]))
    steps = int(round(max(float(f.t[-1]) for f in flights) / SimConfig().dt)) + 1
    check_size(f"the tune {spec.name!r}",
               flight_tune_size(len(train) * len(plants), len(flights) * len(plants),
                                len(grid), steps, len(spec.free)), max_memory_gb)
    deepest = float(grid[-1])
    seconds = max(float(f.t[-1]) for f in flights)
    config = sim_config([p for _, p in plants] + [with_mixer_delay(p, deepest)
                                                  for _, p in plants], seconds)
    devices = runner.devices_of(devices)
    flown = {p: parameter_value(train[0].ctrl, p) for p in spec.free}
    flown_all = {p: parameter_value(train[0].ctrl, p) for p in (*spec.free, *spec.ties)}
    out.say(f"tune {spec.name}: {', '.join(spec.free)} of {spec.controller} on {len(train)} of "
            f"{len(flights)} flights x {len(plants)} plants, margin floor: RMSE grows at most "
            f"{(spec.growth - 1) * 100:g} % at +{spec.floor_s * 1e3:g} ms of Δ_η")
    default_scores = score(flights, plants, flown_all, grid, spec.growth, config)
    # the penalty's unit: the flown RMSE over the training rows that fly (a NaN here would make
    # every loss NaN, every step skipped, and the floor look unmeetable)
    flying = [default_scores[f.log][label]["rmse_m"] for f in train for label, _ in plants
              if default_scores[f.log][label]["rmse_m"] is not None]
    if not flying:
        raise DcjaxError(f"every training flight diverges at the flown gains on every plant of "
                         f"{spec.replay.name!r}: nothing to tune from")
    scale = float(np.mean(flying))
    step = compile_step(spec, config, devices)

    def solve(floor: float, theta0, iterations: int) -> dict:
        data = batch_args(make_batch(train, plants, floor, config, len(devices)))
        run = optimise(spec, lambda th: step(jnp.asarray(th), scale, *data), theta0, out,
                       f"tune {spec.name} (+{floor * 1e3:g} ms)", iterations)
        run["floor_s"] = floor
        return run

    iterations = spec.optimizer["iterations"]
    main = solve(spec.floor_s, encode(flown, spec), iterations)
    if main["best"] is None:
        least = main["least_growth"]
        hint = ""
        if least is not None:
            margins = score(train, plants, all_values(spec, least[1]), grid, spec.growth,
                            config)
            worst = worst_margin(margins, [f.log for f in train], [lb for lb, _ in plants])
            hint = (f"; the least growth found was {least[0]:.3f}, the best margin found "
                    + ("beyond the grid" if worst is None else f"{worst * 1e3:.1f} ms"))
        raise DcjaxError(f"margin floor not met: no {', '.join(spec.free)} within their bounds "
                         f"keep the RMSE growth at most {spec.growth:g} at +"
                         f"{spec.floor_s * 1e3:g} ms of Δ_η on every training flight and plant"
                         f"{hint}")
    tuned = all_values(spec, main["best"]["values"])
    tuned_scores = score(flights, plants, tuned, grid, spec.growth, config)
    # The front: each other floor re-solved from the nearest solved one, outward from the
    # config's (a small step each, as the floors are near each other).
    runs = {spec.floor_s: main}
    below = [f for f in floors if f < spec.floor_s][::-1]
    above = [f for f in floors if f > spec.floor_s]
    for chain in (below, above):
        start = main
        for floor in chain:
            runs[floor] = solve(floor, start["best"]["theta"], iterations)
            start = runs[floor] if runs[floor]["best"] is not None else start
    # Every solution found, scored on the training flights; a floor's front point is the
    # lowest-RMSE one whose worst margin meets it, whichever floor it was solved at (a solution
    # at a higher floor meets the lower ones; the penalty's path can miss a floor between).
    logs, labels = [f.log for f in train], [lb for lb, _ in plants]
    found = []
    for floor in floors:
        if runs[floor]["best"] is None:
            continue
        values = all_values(spec, runs[floor]["best"]["values"])
        margins = (tuned_scores if floor == spec.floor_s
                   else score(train, plants, values, grid, spec.growth, config))
        found.append({"solved_at_floor_s": floor, "gains": values,
                      "rmse_train_m": mean_worst_rmse(margins, logs, labels),
                      "worst_margin_train_s": worst_margin(margins, logs, labels)})
    front = []
    for floor in floors:
        meeting = [p for p in found if p["rmse_train_m"] is not None
                   and meets(p["worst_margin_train_s"], floor)]
        best = min(meeting, key=lambda p: p["rmse_train_m"], default=None)
        front.append({"floor_s": floor, "met": best is not None, **(best or {})})
    result = tune_record(spec, flights, plants, flown_all, tuned, default_scores, tuned_scores,
                         grid)
    result.update(front=front, history=main["history"],
                  wall_s=time.perf_counter() - started)
    out.say(f"  {summary_line(result)}, in {result['wall_s']:.0f} s")
    return result


def summary_line(result: dict) -> str:
    """Held-out RMSE flown → tuned and the floor's count, in words."""
    h = result["held_out"]
    cm = lambda v: "—" if v is None else f"{v * 100:.1f}"  # noqa: E731
    text = (f"held-out RMSE {cm(h['rmse_default_m'])} → {cm(h['rmse_tuned_m'])} cm (worst "
            f"plant)")
    if h["reduction"] is not None:
        text += f", {h['reduction'] * 100:.0f} % lower"
    if h["diverged_tuned"]:
        text += f"; {h['diverged_tuned']} held-out flight-plant pairs diverge with the tuned gains"
    return (text + f"; margin floor met on {h['floor_met']} of "
            f"{h['flights'] * len(result['plants'])} held-out flight-plant pairs")


def flight_tune_size(train_rows: int, score_rows: int, grid: int, steps: int,
                     tangents: int) -> Size:
    """A tune's largest batches and their memory: a gradient step over the training rows (each
    flown as it is, keeping its positions and their tangents, and with the added delay), and a
    scoring batch (every flight and plant with its positions, and at every grid value)."""
    positions = 3 * 8 * steps
    step = gradient_size(2 * train_rows, 0.0, tangents, "forward", "float64")
    step = Size(step.rollouts, step.memory_bytes + train_rows * positions * (1 + tangents))
    scoring = forward_size(score_rows * grid, score_rows * grid, "float64")
    return step + Size(scoring.rollouts, scoring.memory_bytes + score_rows * positions)


def tune_record(spec, flights, plants, flown, tuned, default_scores, tuned_scores, grid) -> dict:
    """tune.json's record: the gains, and per flight the default and tuned RMSE and margins,
    worst over the plants (the largest RMSE, the smallest margin) and per plant."""
    labels = [lb for lb, _ in plants]
    records = []
    for f in flights:
        d, t = default_scores[f.log], tuned_scores[f.log]
        per_plant = {lb: {"rmse_default_m": d[lb]["rmse_m"], "rmse_tuned_m": t[lb]["rmse_m"],
                          "margin_default_s": d[lb]["margin_s"],
                          "margin_tuned_s": t[lb]["margin_s"]} for lb in labels}
        worst_rmse = lambda s: (None if any(s[lb]["rmse_m"] is None for lb in labels)  # noqa
                                else max(s[lb]["rmse_m"] for lb in labels))
        records.append({
            "log": f.log, "split": f.split,
            "rmse_default_m": worst_rmse(d), "rmse_tuned_m": worst_rmse(t),
            "margin_default_s": worst_margin(default_scores, [f.log], labels),
            "margin_tuned_s": worst_margin(tuned_scores, [f.log], labels),
            "meets_floor_tuned": all(t[lb]["rmse_m"] is not None
                                     and meets(t[lb]["margin_s"], spec.floor_s)
                                     for lb in labels),
            "plants": per_plant})

    def mean_of(split, key):
        values = [r[key] for r in records if r["split"] == split]
        return None if not values or None in values else float(np.mean(values))

    test = [r for r in records if r["split"] == "test"]
    held = {"flights": len(test), "rmse_default_m": mean_of("test", "rmse_default_m"),
            "rmse_tuned_m": mean_of("test", "rmse_tuned_m"),
            "floor_met": sum(r["plants"][lb]["rmse_tuned_m"] is not None
                             and meets(r["plants"][lb]["margin_tuned_s"], spec.floor_s)
                             for r in test for lb in labels),
            "diverged_tuned": sum(r["plants"][lb]["rmse_tuned_m"] is None
                                  for r in test for lb in labels)}
    held["reduction"] = (None if not test or None in (held["rmse_default_m"],
                                                      held["rmse_tuned_m"])
                         else 1.0 - held["rmse_tuned_m"] / held["rmse_default_m"])
    return {
        "name": spec.name, "provenance": provenance(spec.raw, "tune"),
        "replay": spec.replay.name, "controller": spec.controller, "plants": labels,
        "free": list(spec.free), "shared": dict(spec.ties),
        "bounds": {p: list(b) for p, b in spec.bounds.items()},
        "gains": {p: float(v) for p, v in tuned.items()},
        "default_gains": {p: float(v) for p, v in flown.items()},
        "margin_floor_s": spec.floor_s, "growth": spec.growth,
        "margin_grid_s": [float(g) for g in grid],
        "train": {"flights": sum(r["split"] == "train" for r in records),
                  "rmse_default_m": mean_of("train", "rmse_default_m"),
                  "rmse_tuned_m": mean_of("train", "rmse_tuned_m")},
        "held_out": held, "flights": records,
        "note": ("predictions from replayed flights on the identified plants, not flown "
                 "results; RMSE and margins are the worst over the plants; a margin of null "
                 "lies beyond the grid's last value"),
    }


# ---- outputs ------------------------------------------------------------------------------------

def gains_toml(spec: FlightTuneSpec, result: dict) -> str:
    """The tuned gains as a gains file `dcjax replay` reads (`gains = "gains.toml"`): every
    parameter the replay flew that differs from the firmware's defaults, and the tuned ones."""
    base = spec.replay.gains[spec.controller]
    defaults = (fw.crazyflie_pid(jnp.float64) if spec.controller == "crazyflie_pid"
                else mel.crazyflie_mellinger(jnp.float64))
    values = {p: parameter_value(base, p) for p in type(base).parameters
              if p not in NOT_TUNABLE
              and parameter_value(base, p) != parameter_value(defaults, p)}
    values.update(result["gains"])
    groups: dict[str, dict] = {}
    for pname in sorted(values):
        group, _, key = pname.rpartition(".")
        groups.setdefault(group, {})[key] = values[pname]
    lines = [f"# {spec.controller} gains tuned by dcjax tune {spec.name} (predicted, not flown: "
             f"docs/tune.md); delayComp.* need the firmware change docs/model.md describes", ""]
    lines += [f"{key} = {value!r}" for key, value in groups.pop("", {}).items()]
    for group, table in groups.items():
        lines += ["", f"[{group}]", *(f"{key} = {value!r}" for key, value in table.items())]
    return "\n".join(lines) + "\n"


def cflib_script(spec: FlightTuneSpec, result: dict) -> str:
    """The lines that set the tuned parameters on the vehicle with cflib (param.set_value);
    compile-time constants and the delayComp stages, which the stock firmware lacks, are
    listed as comments."""
    lines = ['"""Set the gains dcjax tune ' + spec.name + ' predicts on a Crazyflie (cflib).',
             "",
             "Predictions from replayed flights, not flown results: fly them with care, and",
             "check them with a flight as docs/tune.md describes. Values are set in RAM (they",
             'last until a reboot)."""',
             "import cflib.crtp",
             "from cflib.crazyflie import Crazyflie",
             "from cflib.crazyflie.syncCrazyflie import SyncCrazyflie",
             "",
             'URI = "radio://0/80/2M/E7E7E7E7E7"',
             "",
             "cflib.crtp.init_drivers()",
             'with SyncCrazyflie(URI, cf=Crazyflie(rw_cache="./cache")) as scf:']
    if spec.controller == "crazyflie_mellinger":
        lines.append('    scf.cf.param.set_value("stabilizer.controller", "2")   # Mellinger')
    for pname, value in result["gains"].items():
        if pname.startswith("delayComp."):
            lines.append(f"    # {pname} = {value:.6g}: needs the delayComp firmware change "
                         f"(docs/model.md)")
        elif "." not in pname:
            lines.append(f"    # {pname} = {value:.6g}: a compile-time constant (set it in the "
                         f"firmware build)")
        else:
            lines.append(f'    scf.cf.param.set_value("{pname}", "{value:.6g}")')
    return "\n".join(lines) + "\n"


def tune_table(result: dict) -> str:
    """The gains flown and tuned; per flight, split, RMSE and margin, flown and tuned (worst over
    the plants, then their range)."""
    beyond = f">{result['margin_grid_s'][-1] * 1e3:g}"

    def cm(v):
        return "diverged" if v is None else f"{v * 100:.1f}"

    def ms(v):
        return beyond if v is None else f"{v * 1e3:.1f}"

    def spread(r, key, show):
        values = [p[key] for p in r["plants"].values()]
        if None in values:
            return ", ".join(sorted({show(v) for v in values}))
        return f"{show(min(values))}–{show(max(values))}"

    lines = [f"# tune {result['name']}: {result['controller']} on {len(result['plants'])} "
             f"plants", "", "| parameter | flown | tuned |", "|---|---|---|"]
    lines += [f"| {p} | {result['default_gains'][p]:.4g} | {v:.4g} |"
              for p, v in result["gains"].items()]
    lines += ["", f"Margin floor: the RMSE grows at most {(result['growth'] - 1) * 100:g} % at "
              f"+{result['margin_floor_s'] * 1e3:g} ms of Δ_η. RMSE and margin are the worst "
              f"over the plants, then their range over the plants ({beyond} ms: beyond the "
              f"grid).", "",
              "| flight | split | RMSE flown (cm) | RMSE tuned (cm) | tuned, over the plants | "
              "margin flown (ms) | margin tuned (ms) | tuned, over the plants |",
              "|---|---|---|---|---|---|---|---|"]
    for r in result["flights"]:
        lines.append(f"| {r['log']} | {r['split']} | {cm(r['rmse_default_m'])} | "
                     f"{cm(r['rmse_tuned_m'])} | {spread(r, 'rmse_tuned_m', cm)} | "
                     f"{ms(r['margin_default_s'])} | {ms(r['margin_tuned_s'])} | "
                     f"{spread(r, 'margin_tuned_s', ms)} |")
    return "\n".join(lines) + "\n"


def plot_front(result: dict, out_file: str) -> None:
    """Predicted training RMSE against the worst training margin: the flown gains, the tuned
    ones and the front of re-solved floors."""
    plt = pyplot()
    last = result["margin_grid_s"][-1]
    ms = lambda m: (last if m is None else m) * 1e3  # noqa: E731
    train = [r for r in result["flights"] if r["split"] == "train"]
    worst = lambda key: min((r[key] for r in train if r[key] is not None), default=None)  # noqa
    fig, ax = plt.subplots(figsize=(7, 4.5))
    front = [p for p in result["front"] if p["met"]]
    ax.plot([ms(p["worst_margin_train_s"]) for p in front],
            [p["rmse_train_m"] * 100 for p in front], "o-", color="C0",
            label="tuned at each margin floor (front)")
    ax.plot([ms(worst("margin_default_s"))], [result["train"]["rmse_default_m"] * 100], "s",
            color="0.3", ms=9, label="flown gains")
    ax.plot([ms(worst("margin_tuned_s"))], [result["train"]["rmse_tuned_m"] * 100], "*",
            color="C3", ms=14, label=f"tuned (floor +{result['margin_floor_s'] * 1e3:g} ms)")
    ax.axvline(result["margin_floor_s"] * 1e3, color="C3", ls=":", lw=1)
    ax.set(xlabel="worst Δ_η margin over training flights and plants (ms added)",
           ylabel="mean predicted RMSE, training flights (cm)",
           title=f"{result['name']}: tracking error against delay margin")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    save_figure(fig, out_file, dpi=110)
    plt.close(fig)


def write_flight_tune(spec: FlightTuneSpec, result: dict, out_dir: str) -> None:
    """tune.json, tune.md, gains.toml, set_parameters.py and front.png into out_dir."""
    write_json(os.path.join(out_dir, "tune.json"), result)
    atomic_write(os.path.join(out_dir, "tune.md"), tune_table(result))
    atomic_write(os.path.join(out_dir, "gains.toml"), gains_toml(spec, result))
    atomic_write(os.path.join(out_dir, "set_parameters.py"), cflib_script(spec, result))
    plot_front(result, os.path.join(out_dir, "front.png"))


def run_flight_tune_file(path: str, out_dir: str | None = None, progress: bool = True,
                         max_memory_gb: float = DEFAULT_MAX_MEMORY_GB) -> dict:
    """`dcjax tune` of a config with `replay`: tune, then write the outputs (the folder is
    replaced whole when every file is written)."""
    from dcjax.commands.outputs import replaced_folder, writable_folder

    spec = load_flight_tune(path)
    out_dir = writable_folder(out_dir or os.path.join("results", spec.name))
    result = tune_vehicle(spec, progress=progress, max_memory_gb=max_memory_gb)
    with replaced_folder(out_dir) as stage:
        write_flight_tune(spec, result, stage)
    print(f"{spec.name}: {summary_line(result)}; wrote {out_dir}/ (predictions from replayed "
          f"flights, not flown results)")
    return result
