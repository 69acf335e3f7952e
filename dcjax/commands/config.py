"""One config vocabulary for every command (sweep, tune, margin, identify, reproduce, bench).

Every command's TOML is read with these parsers, so a thing is written one way everywhere:

- a **vehicle** is a preset name ("crazyflie", "intel_aero") or a vehicle file path (relative to
  the config), see `dcjax.commands.vehicle_file`;
- a **controller** is one of `CONTROLLER_NAMES` (a list, or "all");
- a **trajectory** is a family name ("circle", "figure8": the paths of docs/model.md §5) or a
  table {family = "circle", radius = 0.8, period = 3.0, label = "small"} overriding the path's
  parameters; a **trajectory set** is `trajectories = [...]` with optional `size_scale = [...]`
  and `speed_scale = [...]` lists whose product scales every entry;
- a **range** is a table {low, high[, log = false]}; a **grid axis** a list of values or a
  table {start, stop, num[, log = false]};
- the **simulation keys** duration, dt, integrator, dtype, delay_read, divergence_bound mean the
  `SimConfig` fields of the same names, in every command;
- every JSON output carries one **provenance** block (`provenance`).

Old spellings are refused with a message that gives the new one (never silently reinterpreted):
a range written [low, high], and tune's `families = [...]` (now `trajectories = [...]`).
"""

from __future__ import annotations

import dataclasses
import os
import warnings

import jax.numpy as jnp
import numpy as np

from dcjax.commands.vehicle_file import load_vehicle, preset_names
from dcjax.errors import DcjaxError, check_choice, check_keys, check_number, show
from dcjax.model.controllers import CONTROLLER_NAMES
from dcjax.model.trajectory import SPEC_PATHS, family_leaves
from dcjax.model.vehicle import PRESETS, Vehicle, atypical_values
from dcjax.sim.clock import SimConfig

FAMILIES = tuple(SPEC_PATHS)
SIM_KEYS = ("duration", "dt", "integrator", "dtype", "delay_read", "divergence_bound")
# Parameters a trajectory table may override, per family (SI units: m, s).
TRAJECTORY_KEYS = {"circle": ("radius", "period", "altitude"),
                   "figure8": ("width", "height", "period", "altitude")}


# ---- vehicles and controllers -----------------------------------------------------------------

def parse_vehicle(where: str, entry, config_dir: str = ".",
                  dtype=jnp.float32) -> tuple[str, Vehicle]:
    """(label, Vehicle) of a vehicles entry: a preset name or a vehicle file (relative paths
    are taken from the config's folder). The label is the entry as written. A vehicle file's
    values far outside any multirotor's range are accepted with a warning each, as
    `dcjax vehicle check` gives them."""
    if not isinstance(entry, str) or not entry:
        raise DcjaxError(f"{where} must be a preset name {list(preset_names())} or a vehicle "
                         f"file path, got {show(entry)}")
    if entry not in PRESETS:
        path = entry if os.path.isabs(entry) else os.path.join(config_dir, entry)
        if os.path.isfile(path):
            vehicle = load_vehicle(path, dtype=dtype)
            for warning in atypical_values(vehicle):      # as `dcjax vehicle check` warns
                warnings.warn(f"{entry}: {warning}", stacklevel=2)
            return entry, vehicle
        if entry.endswith(".toml"):
            raise DcjaxError(f"{where}: vehicle file {path!r} does not exist")
        check_choice(where, entry, preset_names())      # refuses, naming the closest preset
    return entry, PRESETS[entry](dtype=dtype)


def parse_vehicles(where: str, value, config_dir: str = ".") -> dict[str, Vehicle]:
    """A list of vehicles entries → {label: Vehicle}, in order."""
    if isinstance(value, str):
        value = [value]
    if not isinstance(value, list) or not value:
        raise DcjaxError(f"{where} must be a non-empty list of preset names or vehicle files, "
                         f"got {show(value)}")
    out = {}
    for k, entry in enumerate(value):
        label, vehicle = parse_vehicle(f"{where}[{k}]", entry, config_dir)
        if label in out:
            raise DcjaxError(f"{where}: {label!r} is listed twice")
        out[label] = vehicle
    return out


def parse_names(where: str, value, allowed) -> tuple[str, ...]:
    """A non-empty list of names from `allowed` (or "all")."""
    allowed = tuple(allowed)
    if value == "all":
        return allowed
    if isinstance(value, str):
        value = [value]
    if not isinstance(value, list) or not value:
        raise DcjaxError(f"{where} must be a non-empty list (or \"all\"), got {show(value)}")
    names = tuple(check_choice(f"{where} entry", v, allowed) for v in value)
    if len(set(names)) != len(names):
        raise DcjaxError(f"{where} lists an entry twice: {list(names)}")
    return names


def parse_controllers(where: str, value, allowed=CONTROLLER_NAMES) -> tuple[str, ...]:
    return parse_names(where, value, allowed)


# ---- trajectories -------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class PathSpec:
    """One trajectories entry: a family and the parameters it overrides (SI units)."""

    label: str
    family: str
    params: tuple            # ((key, value), ...): hashable

    def leaves(self, size_scale=1.0, speed_scale=1.0, **overrides) -> dict:
        """Trajectory leaves (NumPy, broadcast over the inputs' batch shape)."""
        return family_leaves(self.family, size_scale, speed_scale,
                             **{**dict(self.params), **overrides})


def parse_path(where: str, entry) -> PathSpec:
    if isinstance(entry, str):
        return PathSpec(check_choice(where, entry, FAMILIES), entry, ())
    if not isinstance(entry, dict):
        raise DcjaxError(f"{where} must be a family name {list(FAMILIES)} or a table "
                         f"{{family = ..., ...}}, got {show(entry)}")
    family = check_choice(f"{where}.family", entry.get("family"), FAMILIES)
    check_keys(where, entry, {"family", "label"} | set(TRAJECTORY_KEYS[family]))
    label = entry.get("label", None)
    if label is not None and not isinstance(label, str):
        raise DcjaxError(f"{where}.label must be a string, got {show(label)}")
    params = []
    for key in TRAJECTORY_KEYS[family]:
        if key in entry:
            value = check_number(f"{where}.{key}", entry[key])
            if key != "altitude" and (value < 0 or (value == 0 and key != "height")):
                raise DcjaxError(f"{where}.{key} must be > 0, got {value:g}")
            params.append((key, value))
    if label is None:
        label = family + "".join(f"_{k}{v:g}" for k, v in params)
    return PathSpec(label, family, tuple(params))


def parse_paths(where: str, value) -> tuple[PathSpec, ...]:
    """A `trajectories` list → PathSpecs with distinct labels."""
    if isinstance(value, (str, dict)):
        value = [value]
    if not isinstance(value, list) or not value:
        raise DcjaxError(f"{where} must be a non-empty list of family names {list(FAMILIES)} "
                         f"or tables {{family = ..., ...}}, got {show(value)}")
    paths = tuple(parse_path(f"{where}[{k}]", e) for k, e in enumerate(value))
    labels = [p.label for p in paths]
    if len(set(labels)) != len(labels):
        raise DcjaxError(f"{where}: two entries share the label {labels}; give each a label")
    return paths


def parse_trajectory_set(where: str, table) -> list[dict]:
    """A trajectory set (`trajectories` × `size_scale` × `speed_scale`) → trajectory leaves, one
    dict per path, in the order entry → size → speed."""
    if not isinstance(table, dict):
        raise DcjaxError(f"[{where}] must be a table with 'trajectories', got {show(table)}")
    if "families" in table:
        raise DcjaxError(f"{where}.families is the old spelling: write trajectories = "
                         f"{show(table['families'])} (entries may also be tables with "
                         "family, radius, width, height, period, altitude)")
    check_keys(f"[{where}]", table, {"trajectories", "size_scale", "speed_scale"})
    if "trajectories" not in table:
        raise DcjaxError(f"[{where}] needs trajectories = [...] (e.g. [\"circle\", \"figure8\"])")
    paths = parse_paths(f"{where}.trajectories", table["trajectories"])
    scales = {}
    for key in ("size_scale", "speed_scale"):
        values = table.get(key, [1.0])
        if not isinstance(values, list) or not values:
            raise DcjaxError(f"{where}.{key} must be a non-empty list of numbers, got "
                             f"{show(values)}")
        scales[key] = [check_number(f"{where}.{key}", v, positive=True) for v in values]
    return [p.leaves(size, speed) for p in paths for size in scales["size_scale"]
            for speed in scales["speed_scale"]]


# ---- ranges and grid axes -------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class Range:
    low: float
    high: float
    log: bool = False

    def sample(self, n: int, rng: np.random.Generator) -> np.ndarray:
        if self.log:
            return np.exp(rng.uniform(np.log(self.low), np.log(self.high), n))
        return rng.uniform(self.low, self.high, n)


def parse_range(where: str, spec, minimum: float | None = None, positive: bool = False,
                unit: str = "") -> Range:
    """A range {low, high[, log]}; low <= high, and >= minimum / > 0 when asked."""
    if isinstance(spec, list):
        raise DcjaxError(f"{where} must be a table {{low, high[, log]}}; the list form "
                         f"{show(spec)} is the old spelling: write {{ low = {show(spec[0]) if spec else '...'}, "
                         f"high = {show(spec[-1]) if spec else '...'} }}")
    if not isinstance(spec, dict):
        raise DcjaxError(f"{where} must be a table {{low, high[, log]}}, got {show(spec)}")
    check_keys(where, spec, {"low", "high", "log"})
    for key in ("low", "high"):
        if key not in spec:
            raise DcjaxError(f"{where} needs '{key}' (a range is {{low, high[, log]}})")
    low, high = check_number(f"{where}.low", spec["low"]), check_number(f"{where}.high",
                                                                          spec["high"])
    log = spec.get("log", False)
    if not isinstance(log, bool):
        raise DcjaxError(f"{where}.log must be true or false, got {show(log)}")
    if not low <= high:
        raise DcjaxError(f"{where}: low ({low:g}) must be <= high ({high:g})")
    u = f" {unit}" if unit else ""
    if (positive or log) and low <= 0:
        raise DcjaxError(f"{where}: low must be > 0{u}" + (" for a log range" if log else "")
                         + f", got {low:g}")
    if minimum is not None and low < minimum:
        raise DcjaxError(f"{where}: low must be >= {minimum:g}{u}, got {low:g}")
    return Range(low, high, log)


def parse_grid_axis(where: str, spec) -> np.ndarray:
    """A grid axis: a list of numbers, or {start, stop, num[, log]}."""
    if isinstance(spec, list):
        values = spec
    elif isinstance(spec, dict):
        check_keys(where, spec, {"start", "stop", "num", "log"})
        for key in ("start", "stop", "num"):
            if key not in spec:
                raise DcjaxError(f"{where} needs '{key}' (a grid is {{start, stop, num[, log]}})")
        num = spec["num"]
        if not isinstance(num, int) or isinstance(num, bool) or num < 1:
            raise DcjaxError(f"{where}.num must be an integer >= 1, got {show(num)}")
        start = check_number(f"{where}.start", spec["start"])
        stop = check_number(f"{where}.stop", spec["stop"])
        if spec.get("log", False):
            if start <= 0 or stop <= 0:
                raise DcjaxError(f"{where}: a log grid needs start, stop > 0")
            values = np.geomspace(start, stop, num).tolist()
        else:
            values = np.linspace(start, stop, num).tolist()
    else:
        raise DcjaxError(f"{where} must be a list of values or a table {{start, stop, num}}, "
                         f"got {show(spec)}")
    if len(values) == 0:
        raise DcjaxError(f"{where} is empty: a sweep axis needs at least one value")
    return np.array([check_number(where, v) for v in values], np.float64)


# ---- simulation keys, integers ------------------------------------------------------------------

def parse_int(where: str, value, minimum: int = 0) -> int:
    if not isinstance(value, int) or isinstance(value, bool) or value < minimum:
        raise DcjaxError(f"{where} must be an integer >= {minimum}, got {show(value)}")
    return value


def parse_sim_config(raw: dict, **defaults) -> SimConfig:
    """The SimConfig of a command's config: its SIM_KEYS, over the command's defaults."""
    kw = dict(defaults)
    for key in SIM_KEYS:
        if key in raw:
            value = raw[key]
            kw[key] = (check_number(key, value) if key in ("duration", "dt", "divergence_bound")
                       else value)
    return SimConfig(**kw)


def parse_name(raw: dict, default: str) -> str:
    """A config's `name` (the output folder's): a non-empty string of a folder name; its
    `description`, if any, a string."""
    if not isinstance(raw.get("description", ""), str):
        raise DcjaxError(f"description must be a string, got {show(raw['description'])}")
    name = raw.get("name", default)
    if not isinstance(name, str) or not name.strip() or "/" in name or name in (".", ".."):
        raise DcjaxError(f"name must be a non-empty string without '/' (it names the output "
                         f"folder results/<name>/), got {show(name)}")
    return name


def parse_log_entries(where: str, value, config_dir: str) -> tuple:
    """A list of log paths or {path, start, stop} tables → `LogEntry`s (paths from the config's
    folder; start and stop in s from a log's first row)."""
    from dcjax.sysid.fit import LogEntry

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
