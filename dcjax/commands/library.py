"""The commands as Python functions: `dcjax.reproduce`, `dcjax.sweep`, `dcjax.replay`,
`dcjax.identify`, `dcjax.tune` and `dcjax.margin` take the same vocabulary as their TOML
configs (a path, or a dict whose relative paths count from the current folder), return the
outputs' data, and write nothing unless asked (`result.write(out_dir)`); no progress is shown
unless asked.

Precision is the config's: replay and identification run in float64, a tune or a margin search
in the dtype its config names. Each function runs inside `jax.enable_x64` when its config asks
for float64, so a float64 request is a float64 run whatever JAX's global mode.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import functools
import os
import shutil
import tempfile
import warnings

import jax

from dcjax.commands.outputs import config_name, read_toml
from dcjax.errors import DcjaxError, show


class Record(dict):
    """A dict of one output record whose keys read as attributes too
    (`result.flights[0].ratio`); nested dicts and lists of dicts become Records as well."""

    def __getattr__(self, key):
        try:
            return self[key]
        except KeyError:
            raise AttributeError(f"no field {key!r}; fields: {sorted(self)}") from None

    @classmethod
    def of(cls, value):
        if isinstance(value, dict):
            return cls({k: cls.of(v) for k, v in value.items()})
        if isinstance(value, list):
            return [cls.of(v) for v in value]
        return value


# The table a notebook shows first, by command (the first key present).
HEADLINE_TABLES = {"sweep": ("rows",), "margin": ("records",), "reproduce": ("records",),
                   "replay": ("flights",), "tune": ("flights", "history"),
                   "identify": ("per_log",)}
SHOWN_ROWS = 10


@dataclasses.dataclass
class Result:
    """A command's outputs as data.

    Its fields read as attributes (`result.rows`, `result.meta`; `dir(result)` lists them);
    `to_pandas()` gives its headline table as a DataFrame; `write(out_dir)` writes the command's
    files into a folder (replacing it whole). In a notebook it shows as a short summary and the
    table's first rows; it pickles.

    Attributes:
        command: the command's name ("sweep", "margin", ...).
        data: the command's JSON record, as a `Record` (a dict whose keys read as attributes).
    """

    command: str
    data: Record
    _writer: object = dataclasses.field(repr=False, default=None)

    def __getattr__(self, key):
        if key.startswith("_") or key in ("command", "data"):
            raise AttributeError(key)
        return getattr(self.data, key)

    def __dir__(self):
        return sorted({"command", "data", "write", "to_pandas", *self.data})

    def __repr__(self):
        fields = ", ".join(f"{k} {_size(v)}" for k, v in self.data.items()
                           if isinstance(v, (list, dict)))
        return f"<dcjax {self.command} result: {fields}>"

    def _headline(self) -> list[dict]:
        """The headline table's rows (a list of records: a sweep's rows, a margin's records,
        a replay's flights, ...), [] when the command made none."""
        for key in HEADLINE_TABLES.get(self.command, ()):
            rows = self.data.get(key)
            if isinstance(rows, list) and rows and isinstance(rows[0], dict):
                return rows
        return []

    def _repr_markdown_(self):
        rows = self._headline()
        head = f"**dcjax {self.command}**: " + ", ".join(
            f"`{k}` {_size(v)}" for k, v in self.data.items() if isinstance(v, (list, dict)))
        if not rows:
            return head
        columns = [k for k in rows[0] if not isinstance(rows[0][k], (dict, list))]
        lines = ["| " + " | ".join(columns) + " |", "|" + " --- |" * len(columns)]
        for row in rows[:SHOWN_ROWS]:
            lines.append("| " + " | ".join(_cell(row.get(c)) for c in columns) + " |")
        more = (f"\n\n{len(rows) - SHOWN_ROWS} more rows: `.to_pandas()` has them all"
                if len(rows) > SHOWN_ROWS else "")
        return head + "\n\n" + "\n".join(lines) + more

    def to_pandas(self, key: str | None = None):
        """The headline table (or the list of records under `key`) as a pandas DataFrame:
        one column per scalar field, a missing number as NaN, and float32 results (a float32
        sweep's or margin's) as float32 columns. Needs pandas (`pip install pandas`)."""
        try:
            import pandas as pd
        except ImportError:
            raise DcjaxError("to_pandas needs pandas: pip install pandas") from None
        rows = self._headline() if key is None else self.data.get(key)
        if not isinstance(rows, list):
            raise DcjaxError(f"to_pandas: {key!r} is not a list of records; lists: "
                             f"{sorted(k for k, v in self.data.items() if isinstance(v, list))}")
        frame = pd.DataFrame([{k: v for k, v in r.items() if not isinstance(v, (dict, list))}
                              for r in rows])
        float32 = self._dtype() == "float32"
        for name in frame.columns:
            values = list(frame[name])
            numbers = all(v is None or (isinstance(v, (int, float)) and not isinstance(v, bool))
                          for v in values)
            if numbers and not all(isinstance(v, int) for v in values):
                frame[name] = frame[name].astype("float32" if float32 else "float64")
        return frame

    def _dtype(self):
        """The dtype the rollouts ran in, where the record says it (a sweep's sim_config)."""
        for source in (self.data, self.data.get("meta", {}).get("sim_config", {}),
                       self.data.get("sim_config") or {}, self.data.get("config") or {}):
            if isinstance(source, dict) and isinstance(source.get("dtype"), str):
                return source["dtype"]
        return None

    def write(self, out_dir: str) -> str:
        """Write the command's output files into out_dir (the CLI's outputs); returns it."""
        from dcjax.commands.outputs import writable_folder

        self._writer(writable_folder(out_dir))
        return out_dir


def _size(value) -> str:
    if isinstance(value, list):
        return f"[{len(value)} record{'s' * (len(value) != 1)}]"
    return f"{{{len(value)} key{'s' * (len(value) != 1)}}}"


def _cell(value) -> str:
    if isinstance(value, float):
        return f"{value:.4g}"
    return "" if value is None else str(value)


def _write(write, args: tuple, staged: bool, float64: bool, out_dir: str) -> None:
    """`write(*args, out_dir)`: into a fresh folder that replaces out_dir whole once written
    when `staged`, and in JAX's 64-bit mode when `float64` (the precision the command ran in:
    a writer may fly the model again for its plots)."""
    from dcjax.commands.outputs import replaced_folder

    with jax.enable_x64(True) if float64 else contextlib.nullcontext():
        if not staged:
            write(*args, out_dir)
            return
        with replaced_folder(out_dir) as stage:
            write(*args, stage)


def writer(write, *args, staged: bool = False, float64: bool = False):
    """A Result's writer, `write(*args, out_dir)`: a partial of a module-level function, so
    that a Result pickles."""
    return functools.partial(_write, write, args, staged, float64)


def _write_files(files: dict, out_dir: str) -> None:
    for n, content in files.items():
        with open(os.path.join(out_dir, n), "wb") as f:
            f.write(content)


def _reproduction_writer(run, records, scaled, claims, traces, out_dir: str) -> None:
    from dcjax.commands import reproduce as command

    command.write_reproduction(out_dir, run, records, scaled, claims, traces)


def _config(config, kind: str) -> tuple[dict, str, str]:
    """(raw dict, name, folder its relative paths count from) of a path or a dict."""
    if isinstance(config, (str, os.PathLike)):
        path = os.fspath(config)
        return read_toml(path, kind), config_name(path), os.path.dirname(os.path.abspath(path))
    if isinstance(config, dict):
        return dict(config), kind, os.getcwd()
    raise DcjaxError(f"a {kind} config must be a TOML file's path or a dict, got {show(config)}")


def _precision(dtype: str):
    return jax.enable_x64(True) if dtype == "float64" else contextlib.nullcontext()


def replay(config, *, progress: bool = False, max_memory_gb: float | None = None) -> Result:
    """Re-fly logged flights with the vehicle's firmware controller (docs/replay.md), in
    float64.

    Args:
        config: a replay config: a TOML file's path, or a dict of its keys (`vehicle`, `logs`,
            `controller`, `[whatif]`, ...; relative paths count from the file, or from the
            current folder for a dict).
        progress: show a progress bar on stderr.
        max_memory_gb: refuse a batch whose estimated peak exceeds this (default 8).

    Returns:
        A `Result`: `.flights` (one record per flight: `log`, `ratio`, `replay_error_m`,
        `predicted_z_offset_m`, `whatif`, ...), `.plants` with candidate plants;
        `.write(out_dir)` writes replay.json, replay.md and the plots.

    Raises:
        DcjaxError: for a bad config key or value, a missing log, or a log the controller
            contradicts (one message, naming the key or file).
    """
    from dcjax.commands import replay as command
    from dcjax.commands.sizing import DEFAULT_MAX_MEMORY_GB

    raw, name, folder = _config(config, "replay")
    with jax.enable_x64(True):
        spec = command.parse_replay(raw, name=name, config_dir=folder)
        result, ordered = command.replay_flights(spec, progress,
                                                 max_memory_gb or DEFAULT_MAX_MEMORY_GB)

    return Result("replay", Record.of(result),
                  writer(command.write_outputs, spec, result, ordered, staged=True,
                         float64=True))


def identify(config, *, progress: bool = False) -> Result:
    """Identify a vehicle's actuation delay, motor lag and thrust map from its logs
    (docs/identify.md), in float64.

    Args:
        config: an identify config: a TOML file's path, or a dict of its keys (`logs`,
            `format`, `model`, `base`, ...; relative paths as for `replay`).
        progress: show progress on stderr.

    Returns:
        A `Result`: `.estimates`, `.per_log`, `.train_nrmse`, ...; `.vehicle` is the
        identified `Vehicle` (None when the estimates make no valid vehicle, `.plant_refused`
        says why); `.write(out_dir)` writes identify.json, plant.toml and the plots.

    Raises:
        DcjaxError: for a bad config key or value, or a log that cannot be read.
    """
    from dcjax.commands import identify as command

    raw, name, folder = _config(config, "identify")
    with jax.enable_x64(True):
        spec = command.parse_identify(raw, name=name, config_dir=folder)
        fit, result, plant = command.identify_fit(spec, progress)
    out = Result("identify", Record.of(result),
                 writer(command.write_outputs, spec, fit, result, plant, float64=True))
    out.data["vehicle"] = plant         # the identified Vehicle (None: no valid vehicle)
    return out


def tune(config, *, progress: bool = False) -> Result:
    """Tune by gradient descent (docs/tune.md).

    Args:
        config: a tune config: a TOML file's path, or a dict of its keys. With `replay` (a
            replay config), it tunes a real vehicle's firmware gains and compensation stages
            through its replayed flights within a delay margin, in float64; otherwise the
            chapter's compensation (Λ_f, Δ_f, Λ_η, Δ_η) on simulated flights, in the config's
            `dtype`.
        progress: show a progress bar on stderr.

    Returns:
        A `Result`. Through flights: `.gains`, `.flights` (per flight and plant: RMSE and
        margin, flown and tuned), `.held_out`, `.front`; `.write(out_dir)` writes tune.json,
        tune.md, gains.toml, set_parameters.py and front.png. Otherwise:
        `.final_lead_times`, `.final_rmse_m`, `.history`, ...; `.write(out_dir)` writes
        tune.json and convergence.png.

    Raises:
        DcjaxError: for a bad config key or value, or a margin floor no solution meets.
    """
    from dcjax.commands import tune as command
    from dcjax.commands import tune_flights

    raw, name, folder = _config(config, "tune")
    if tune_flights.is_flight_tune(raw):
        with jax.enable_x64(True):
            spec = tune_flights.parse_flight_tune(raw, name=name, config_dir=folder)
            result = tune_flights.tune_vehicle(spec, progress=progress)
        return Result("tune", Record.of(result),
                      writer(tune_flights.write_flight_tune, spec, result, staged=True,
                             float64=True))
    spec = command.parse_tune(raw, name=name, config_dir=folder)
    with _precision(spec.config.dtype):
        result = command.tune(spec, progress=progress)
    return Result("tune", Record.of(result), writer(command.write_tune, result))


def margin(config=None, *, progress: bool = False, **keys) -> Result:
    """Delay margins: how much more Δ_f, Δ_η or delay scale each controller tolerates within an
    RMSE budget (docs/margin.md).

    Args:
        config: a margin config's path or dict (None: the defaults).
        progress: show a progress bar on stderr.
        **keys: config keys that override the config's (`vehicles=["crazyflie"]`,
            `controllers=["comb_dc"]`, `margins=["mixer_delay"]`, ...).

    Returns:
        A `Result`: `.records` (one per vehicle × controller × margin × path: `value`, the
        largest delay within the budget, and how it was found); `.write(out_dir)` writes
        margin.json, margin.md and margin.png.

    Raises:
        DcjaxError: for an unknown key (with the closest match) or a bad value.
    """
    from dcjax.commands import margin as command

    raw, name, folder = _config(config if config is not None else {}, "margin")
    if "paths" in keys:
        warnings.warn("margin(paths=...) is deprecated and goes in the next release: use "
                      "trajectories=...", FutureWarning, stacklevel=2)
        keys["trajectories"] = keys.pop("paths")
    raw.update(keys)
    spec = command.parse_margin(raw, name=name, config_dir=folder)
    with _precision(spec.config.dtype):
        result = command.run_margin(spec, None, progress=progress)
    return Result("margin", Record.of(result), writer(command.write_margin, result))


def reproduce(*, duration: float = 10.0, delay_scales=(1, 2, 3, 4, 5, 6), vehicles=None,
              delay_read: str = "exact", progress: bool = False) -> Result:
    """The chapter's experiment (docs/reproduce.md): 5 controllers × the vehicles × 2 paths,
    and the delay-scale study.

    Args:
        duration: each flight's length, s.
        delay_scales: the factors the delay-scale study multiplies Δ_f, Δ_η and 1/λ_η by.
        vehicles: `{label: Vehicle}` to fly (default the two presets).
        delay_read: how a delay line reads between ticks: "exact" or "interpolate"
            (`SimConfig.delay_read`).
        progress: show a progress bar on stderr.

    Returns:
        A `Result`: `.records` (nominal flights: RMSE per controller, vehicle and path),
        `.delay_scale`, `.claims` (the chapter's claims and their verdicts; presets only) and
        `.table` (Markdown); `.write(out_dir)` writes the command's files and figures.
    """
    from dcjax.commands import reproduce as command
    from dcjax.sim.clock import SimConfig

    config = SimConfig(duration=duration, delay_read=delay_read)
    run, records, scaled, claims, traces = command.reproduction(
        config, tuple(delay_scales), progress, vehicles)
    data = {**run, "records": records, "delay_scale": scaled, "claims": claims,
            "table": command.results_table(records, claims, scaled)}
    return Result("reproduce", Record.of(data),
                  writer(_reproduction_writer, run, records, scaled, claims, traces))


def sweep(config, *, progress: bool = False, chunk_size: int | None = None,
          max_memory_gb: float | None = None) -> Result:
    """A parameter sweep (docs/sweep.md), in its config's dtype.

    The sweep runs in a scratch folder (its chunks are how it resumes), removed once its rows
    are read.

    Args:
        config: a sweep config's path or dict (`vehicles`, `controllers`, `[grid]`,
            `[random]`, ...).
        progress: show a progress bar on stderr.
        chunk_size: rollouts per compiled call (default: the config's `chunk_size`, 1024).
        max_memory_gb: refuse a sweep whose estimated peak exceeds this (default 8).

    Returns:
        A `Result`: `.rows` (one record per rollout, as results.csv has them: its axes,
        rmse_m, diverged, ...) and `.meta` (the summary, timings, provenance);
        `.write(out_dir)` writes results.csv, meta.json and the plots.

    Raises:
        DcjaxError: for an unknown key (with the closest match) or a bad value.
    """
    from dcjax.commands import sweep as command
    from dcjax.commands.sizing import DEFAULT_MAX_MEMORY_GB

    raw, name, folder = _config(config, "sweep")
    spec = command.parse_sweep(raw, name=name, config_dir=folder,
                               max_memory_gb=max_memory_gb or DEFAULT_MAX_MEMORY_GB)
    scratch = tempfile.mkdtemp(prefix=f"dcjax-sweep-{name}-")
    try:
        with _precision(spec.config.dtype):
            meta = command.run_sweep(spec, scratch, progress=progress, chunk_size=chunk_size)
        with open(os.path.join(scratch, "results.csv"), newline="") as f:
            rows = [{k: _number(v) for k, v in row.items()} for row in csv.DictReader(f)]
        files = {n: open(os.path.join(scratch, n), "rb").read() for n in os.listdir(scratch)
                 if os.path.isfile(os.path.join(scratch, n))}
    finally:
        shutil.rmtree(scratch, ignore_errors=True)

    return Result("sweep", Record.of({"rows": rows, "meta": meta}),
                  writer(_write_files, files, staged=True))


def _number(text: str):
    """A results.csv cell as a number where it is one (true/false as booleans, empty as None)."""
    if text.lower() in ("true", "false"):
        return text.lower() == "true"
    if text == "":
        return None
    try:
        return int(text)
    except ValueError:
        try:
            return float(text)
        except ValueError:
            return text
