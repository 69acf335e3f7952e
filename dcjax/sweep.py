"""`dcjax sweep`: many rollouts from a TOML config, vmapped in chunks and sharded over devices.

A config names vehicles, controllers, trajectory families and axes (SPEC units). Grid axes form
a cartesian product; random axes are sampled with a seeded generator; both combine. Rows are
enumerated vehicle → trajectory → controller → point, and cut into fixed-size chunks that never
mix vehicles (a vehicle's loop rates are its static structure). Each chunk runs as one compiled
call — padded to the full chunk size, so every chunk of a vehicle reuses one executable — and is
written to `chunks/` atomically as it finishes; `--resume` skips finished chunks. Several
processes started with `jax.distributed` split the chunks between them (see `run_sweep`).
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import io
import json
import math
import os
import time

import jax
import numpy as np

from dcjax.controllers import CONTROLLER_NAMES, controller, known_compensation
from dcjax.errors import DcjaxError, check_choice, check_keys, check_number
from dcjax.files import atomic_write, config_name, read_toml
from dcjax.closed_loop import SimConfig, capacities_for, check_delays, loop_structure, rollout
from dcjax.trajectory import Trajectory, family_leaves, peak_thrust_to_weight
from dcjax.vehicle import PRESETS, Vehicle

TRAJECTORY_FAMILIES = ("circle", "figure8")
# Axis name → (what it sets, unit, families it applies to or None for all).
AXES = {
    "delay_scale": ("plant", "", None),
    "position_delay": ("plant", "s", None),
    "mixer_delay": ("plant", "s", None),
    "motor_gain": ("plant", "1/s", None),
    "comp_lambda_f_xy": ("compensator", "1/s", None),
    "comp_lambda_f_z": ("compensator", "1/s", None),
    "comp_delta_f": ("compensator", "s", None),
    "comp_lambda_eta": ("compensator", "1/s", None),
    "comp_delta_eta": ("compensator", "s", None),
    "radius": ("trajectory", "m", ("circle",)),
    "width": ("trajectory", "m", ("figure8",)),
    "height": ("trajectory", "m", ("figure8",)),
    "period": ("trajectory", "s", None),
    "altitude": ("trajectory", "m", None),
    "size_scale": ("trajectory", "", None),
    "speed_scale": ("trajectory", "", None),
}
POSITIVE_AXES = {"delay_scale", "motor_gain", "comp_lambda_f_xy", "comp_lambda_f_z",
                 "comp_lambda_eta", "radius", "width", "period", "size_scale", "speed_scale"}
TOP_KEYS = {"name", "vehicles", "controllers", "trajectories", "duration", "dt", "seed",
            "compensators", "chunk_size", "integrator", "dtype", "grid", "random",
            "divergence_bound", "description"}
RESULT_COLUMNS = ("rmse_m", "max_err_m", "diverged", "diverged_at_s")
DEFAULT_CHUNK = 1024


@dataclasses.dataclass(frozen=True)
class SweepSpec:
    """A parsed, validated sweep config."""

    name: str
    vehicles: tuple
    controllers: tuple
    trajectories: tuple
    axes: tuple                 # swept axis names, in column order
    points: dict                # axis → (P,) values; every point is one combination
    compensators: str           # "known" or "nominal"
    config: SimConfig
    chunk_size: int
    raw: dict

    @property
    def n_points(self) -> int:
        return len(next(iter(self.points.values()))) if self.points else 1

    @property
    def n_rollouts(self) -> int:
        return len(self.vehicles) * len(self.trajectories) * len(self.controllers) * self.n_points


def _axis_values(name, spec, where):
    """An axis's grid values: a list, or {start, stop, num[, log]}."""
    if isinstance(spec, list):
        values = spec
    elif isinstance(spec, dict):
        check_keys(f"{where}.{name}", spec, {"start", "stop", "num", "log"})
        for key in ("start", "stop", "num"):
            if key not in spec:
                raise DcjaxError(f"{where}.{name} needs '{key}' (a grid is start, stop, num)")
        num = spec["num"]
        if not isinstance(num, int) or isinstance(num, bool) or num < 1:
            raise DcjaxError(f"{where}.{name}.num must be an integer >= 1, got {num!r}")
        start, stop = check_number(f"{where}.{name}.start", spec["start"]), check_number(
            f"{where}.{name}.stop", spec["stop"])
        if spec.get("log", False):
            if start <= 0 or stop <= 0:
                raise DcjaxError(f"{where}.{name}: a log grid needs start, stop > 0")
            values = np.geomspace(start, stop, num).tolist()
        else:
            values = np.linspace(start, stop, num).tolist()
    else:
        raise DcjaxError(f"{where}.{name} must be a list of values or a table "
                         f"{{start, stop, num}}, got {spec!r}")
    if len(values) == 0:
        raise DcjaxError(f"{where}.{name} is empty: a sweep axis needs at least one value")
    return np.array([check_number(f"{where}.{name}", v) for v in values], np.float64)


def _random_values(name, spec, n, rng):
    if not isinstance(spec, dict):
        raise DcjaxError(f"random.{name} must be a table {{low, high[, log]}}, got {spec!r}")
    check_keys(f"random.{name}", spec, {"low", "high", "log"})
    for key in ("low", "high"):
        if key not in spec:
            raise DcjaxError(f"random.{name} needs '{key}'")
    low, high = check_number(f"random.{name}.low", spec["low"]), check_number(f"random.{name}.high",
                                                                    spec["high"])
    if not low <= high:
        raise DcjaxError(f"random.{name}: low ({low:g}) must be <= high ({high:g})")
    if spec.get("log", False):
        if low <= 0:
            raise DcjaxError(f"random.{name}: a log-uniform range needs low > 0, got {low:g}")
        return np.exp(rng.uniform(np.log(low), np.log(high), n))
    return rng.uniform(low, high, n)


def _string_list(name, value, allowed):
    if value == "all":
        return tuple(allowed)
    if isinstance(value, str):
        value = [value]
    if not isinstance(value, list) or not value:
        raise DcjaxError(f"{name} must be a non-empty list (or \"all\"), got {value!r}")
    return tuple(check_choice(f"{name} entry", v, allowed) for v in value)


def parse_sweep(raw: dict, name: str = "sweep") -> SweepSpec:
    """Validate a sweep config (a dict as read from TOML). Raises DcjaxError."""
    check_keys("the sweep config", raw, TOP_KEYS)
    vehicles = _string_list("vehicles", raw.get("vehicles", ["crazyflie"]), PRESETS)
    controllers = _string_list("controllers", raw.get("controllers", "all"), CONTROLLER_NAMES)
    trajectories = _string_list("trajectories", raw.get("trajectories", ["figure8"]),
                                TRAJECTORY_FAMILIES)
    compensators = check_choice("compensators", raw.get("compensators", "known"),
                                ("known", "nominal"))
    sim_kw = {k: raw[k] for k in ("duration", "dt", "integrator", "dtype", "divergence_bound")
              if k in raw}
    for k in ("duration", "dt", "divergence_bound"):
        if k in sim_kw:
            sim_kw[k] = check_number(k, sim_kw[k])
    seed = raw.get("seed", 0)
    if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
        raise DcjaxError(f"seed must be an integer >= 0, got {seed!r}")
    chunk = raw.get("chunk_size", DEFAULT_CHUNK)
    if not isinstance(chunk, int) or isinstance(chunk, bool) or chunk < 1:
        raise DcjaxError(f"chunk_size must be an integer >= 1, got {chunk!r}")

    grid = raw.get("grid", {})
    random = dict(raw.get("random", {}))
    if not isinstance(grid, dict) or not isinstance(random, dict):
        raise DcjaxError("[grid] and [random] must be tables")
    samples = random.pop("samples", 0 if not random else None)
    if random and (not isinstance(samples, int) or isinstance(samples, bool) or samples < 1):
        raise DcjaxError(f"random.samples must be an integer >= 1, got {samples!r}")
    check_keys("[grid]", grid, AXES)
    check_keys("[random]", random, AXES)
    both = set(grid) & set(random)
    if both:
        raise DcjaxError(f"axis {sorted(both)[0]!r} is in both [grid] and [random]")
    for axis in list(grid) + list(random):
        families = AXES[axis][2]
        if families and not set(trajectories) <= set(families):
            raise DcjaxError(f"axis {axis!r} applies only to {list(families)}, but the sweep "
                             f"flies {list(trajectories)}: use size_scale or sweep that family")

    grid_values = {a: _axis_values(a, s, "grid") for a, s in grid.items()}
    mesh = np.meshgrid(*grid_values.values(), indexing="ij") if grid_values else []
    points = {a: m.ravel() for a, m in zip(grid_values, mesh)}
    n_grid = len(next(iter(points.values()))) if points else 1
    if random:
        rng = np.random.default_rng(seed)
        draws = {a: _random_values(a, s, samples, rng) for a, s in sorted(random.items())}
        points = {a: np.repeat(v, samples) for a, v in points.items()}
        points.update({a: np.tile(v, n_grid) for a, v in draws.items()})
    for axis, values in points.items():
        if axis in POSITIVE_AXES and np.any(values <= 0):
            raise DcjaxError(f"axis {axis!r} must be > 0 {AXES[axis][1]}, got "
                             f"{float(values.min()):g}")
        if np.any(values < 0):
            raise DcjaxError(f"axis {axis!r} must be >= 0 {AXES[axis][1]}, got "
                             f"{float(values.min()):g}")
    config = _sim_config(vehicles, points, sim_kw)
    return SweepSpec(name=str(raw.get("name", name)), vehicles=vehicles, controllers=controllers,
                     trajectories=trajectories, axes=tuple(points), points=points,
                     compensators=compensators, config=config, chunk_size=chunk, raw=raw)


def _sim_config(vehicles, points, sim_kw) -> SimConfig:
    """SimConfig with ring buffers sized for the longest delay in the sweep (static: one value
    for the whole sweep, so it never recompiles between chunks)."""
    config = SimConfig(**sim_kw)
    scale = float(np.max(points.get("delay_scale", [1.0])))
    for vname in vehicles:
        veh = PRESETS[vname]()
        d_f = float(np.max(points.get("position_delay", [float(veh.position_delay)]))) * scale
        d_eta = float(np.max(points.get("mixer_delay", [float(veh.mixer_delay)]))) * scale
        config = capacities_for(veh, config, d_f, d_eta)
    return config


def load_sweep(path: str) -> SweepSpec:
    """Read and validate a sweep TOML file."""
    return parse_sweep(read_toml(path, "sweep"), name=config_name(path))


@dataclasses.dataclass(frozen=True)
class Chunk:
    index: int
    vehicle: str
    start: int          # first global row
    stop: int


def plan_chunks(spec: SweepSpec, n_devices: int = 1) -> list[Chunk]:
    """Fixed chunks (a multiple of the device count) that never cross a vehicle boundary."""
    size = max(n_devices, (spec.chunk_size // n_devices) * n_devices)
    per_vehicle = spec.n_rollouts // len(spec.vehicles)
    chunks = []
    for k, vname in enumerate(spec.vehicles):
        for start in range(k * per_vehicle, (k + 1) * per_vehicle, size):
            chunks.append(Chunk(len(chunks), vname, start, min(start + size,
                                                               (k + 1) * per_vehicle)))
    return chunks


def row_labels(spec: SweepSpec, rows: np.ndarray):
    """(trajectory, controller, point index) of global rows of one vehicle."""
    per_vehicle = spec.n_rollouts // len(spec.vehicles)
    local = rows % per_vehicle
    n_c, n_p = len(spec.controllers), spec.n_points
    return local // (n_c * n_p), (local // n_p) % n_c, local % n_p


def build_batch(spec: SweepSpec, vname: str, rows: np.ndarray):
    """The (Vehicle, Controller, Trajectory) batch for global rows of one vehicle, plus the
    effective plant values per row (for the CSV)."""
    dtype = spec.config.jnp_dtype
    traj_idx, ctrl_idx, point_idx = row_labels(spec, rows)
    pts = {a: v[point_idx] for a, v in spec.points.items()}
    n = len(rows)
    base = PRESETS[vname](dtype=dtype)
    scale = pts.get("delay_scale", np.ones(n))
    plant = {
        "position_delay": pts.get("position_delay", np.full(n, float(base.position_delay))) * scale,
        "mixer_delay": pts.get("mixer_delay", np.full(n, float(base.mixer_delay))) * scale,
        "motor_gain": pts.get("motor_gain", np.full(n, float(base.motor_gain))) / scale,
    }
    vehicles = jax.tree.map(lambda x: np.broadcast_to(np.asarray(x), (n,) + np.shape(x)), base)
    vehicles = dataclasses.replace(vehicles, **plant)

    nominal = [controller(c, base, dtype=dtype) for c in spec.controllers]
    ctrls = jax.tree.map(lambda *xs: np.stack(xs)[ctrl_idx], *nominal)
    if spec.compensators == "known":
        ctrls = jax.tree.map(np.asarray, jax.vmap(known_compensation)(ctrls, vehicles))
    overrides = {}
    if "comp_lambda_f_xy" in pts or "comp_lambda_f_z" in pts:
        lam = np.array(ctrls.comp_lambda_f)
        lam[:, 0] = pts.get("comp_lambda_f_xy", lam[:, 0])
        lam[:, 1] = pts.get("comp_lambda_f_z", lam[:, 1])
        overrides["comp_lambda_f"] = lam
    for axis in ("comp_delta_f", "comp_lambda_eta", "comp_delta_eta"):
        if axis in pts:
            overrides[axis] = pts[axis]
    ctrls = dataclasses.replace(ctrls, **overrides)

    leaves = {k: np.zeros((n,) + s) for k, s in (("center", (3,)), ("amplitude", (3,)),
                                                  ("omega", (3,)), ("phase", (3,)),
                                                  ("yaw", (4,)))}
    for f, family in enumerate(spec.trajectories):
        sel = traj_idx == f
        fam = family_leaves(family, **{a: v[sel] for a, v in pts.items()
                                       if AXES[a][0] == "trajectory"})
        for k in leaves:
            leaves[k][sel] = fam[k]
    trajs = Trajectory(**leaves)
    cast = lambda tree: jax.tree.map(lambda x: np.asarray(x, dtype), tree)  # noqa: E731
    return (cast(vehicles), cast(ctrls), cast(trajs)), plant, (traj_idx, ctrl_idx, point_idx)


def _csv_rows(spec, vname, rows, plant, labels, metrics):
    traj_idx, ctrl_idx, point_idx = labels
    out = []
    for k, row in enumerate(rows):
        rec = {"index": int(row), "vehicle": vname, "controller": spec.controllers[ctrl_idx[k]],
               "trajectory": spec.trajectories[traj_idx[k]]}
        for axis in spec.axes:
            rec[axis] = repr(float(spec.points[axis][point_idx[k]]))
        for key in ("position_delay", "mixer_delay", "motor_gain"):
            rec[f"plant_{key}"] = repr(float(plant[key][k]))
        rmse, max_err = float(metrics.rmse[k]), float(metrics.max_err[k])
        diverged = bool(metrics.diverged[k]) or not math.isfinite(rmse)
        rec.update(rmse_m=repr(rmse), max_err_m=repr(max_err), diverged=str(diverged).lower(),
                   diverged_at_s=repr(float(metrics.diverged_at[k])) if diverged else "")
        out.append(rec)
    return out


def csv_columns(spec: SweepSpec):
    return (("index", "vehicle", "controller", "trajectory") + spec.axes
            + ("plant_position_delay", "plant_mixer_delay", "plant_motor_gain") + RESULT_COLUMNS)


def _chunk_path(out_dir, chunk: Chunk):
    return os.path.join(out_dir, "chunks", f"chunk_{chunk.index:06d}.csv")


def spec_fingerprint(spec: SweepSpec, chunks) -> str:
    payload = json.dumps({"raw": spec.raw, "chunks": [dataclasses.astuple(c) for c in chunks],
                          "config": dataclasses.asdict(spec.config)}, sort_keys=True, default=str)
    return hashlib.sha256(payload.encode()).hexdigest()[:16]


class _CompileCounter:
    """Counts XLA backend compilations while active (JAX's monitoring events)."""

    def __init__(self):
        self.count = 0
        self.active = False
        jax.monitoring.register_event_duration_secs_listener(self._on_event)

    def _on_event(self, name, _duration, **_kw):
        if self.active and name == "/jax/core/compile/backend_compile_duration":
            self.count += 1


_COUNTER: _CompileCounter | None = None


def _compile_counter() -> _CompileCounter:
    global _COUNTER
    if _COUNTER is None:
        _COUNTER = _CompileCounter()
    return _COUNTER


def _sharded_program(spec, args, devices):
    """jit(vmap(rollout)) compiled for this chunk shape, inputs sharded over `devices`."""
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    mesh = Mesh(np.array(devices), ("batch",))
    sharding = NamedSharding(mesh, PartitionSpec("batch"))
    fn = jax.jit(jax.vmap(lambda v, c, t: rollout(v, c, t, spec.config)),
                 in_shardings=sharding, out_shardings=sharding)
    placed = jax.device_put(args, sharding)
    return fn.lower(*placed).compile(), sharding


def run_sweep(spec: SweepSpec, out_dir: str, resume: bool = False, progress: bool = True,
              chunk_size: int | None = None, process_index: int | None = None,
              process_count: int | None = None, stop_after_chunks: int | None = None) -> dict:
    """Run (or finish) a sweep into out_dir. Returns the meta dict.

    Multi-process: after `jax.distributed.initialize(...)`, every process calls this with the
    same config and out_dir (a shared filesystem); process p runs chunks p, p + P, p + 2P, ...
    on its local devices, and process 0 waits for the others and merges results.csv.
    """
    if chunk_size is not None:
        spec = dataclasses.replace(spec, chunk_size=chunk_size)
    pid = jax.process_index() if process_index is None else process_index
    nproc = jax.process_count() if process_count is None else process_count
    devices = jax.local_devices()
    chunks = plan_chunks(spec, len(devices))
    fingerprint = spec_fingerprint(spec, chunks)
    os.makedirs(os.path.join(out_dir, "chunks"), exist_ok=True)
    state_path = os.path.join(out_dir, "state.json")
    if os.path.exists(state_path):
        with open(state_path) as f:
            state = json.load(f)
        if state["fingerprint"] != fingerprint:
            raise DcjaxError(f"{out_dir} holds a different sweep (config, chunking or device "
                             "count changed); choose another --out or delete it")
        done_any = any(os.path.exists(_chunk_path(out_dir, c)) for c in chunks)
        if done_any and not resume and nproc == 1:
            raise DcjaxError(f"{out_dir} already holds results of this sweep: pass --resume to "
                             "finish it, or choose another --out")
    elif pid == 0:
        atomic_write(state_path, json.dumps({"fingerprint": fingerprint,
                                             "n_chunks": len(chunks)}))
    for vname in spec.vehicles:
        probe = PRESETS[vname]()
        _warn_infeasible(spec, probe)

    mine = [c for c in chunks if c.index % nproc == pid]
    todo = [c for c in mine if not os.path.exists(_chunk_path(out_dir, c))]
    counter = _compile_counter()   # counts compilations of the rollout programs only
    compile_before = counter.count
    bar = _progress_bar(spec.n_rollouts, sum(c.stop - c.start for c in chunks) - sum(
        c.stop - c.start for c in todo), progress, f"sweep {spec.name}")
    programs, compile_s, t_start = {}, 0.0, time.perf_counter()
    size = chunks[0].stop - chunks[0].start if chunks else 0
    try:
        for n_done, chunk in enumerate(todo):
            if stop_after_chunks is not None and n_done >= stop_after_chunks:
                break
            rows = np.arange(chunk.start, chunk.stop)
            padded = np.concatenate([rows, np.full(size - len(rows), rows[-1])])
            args, plant, labels = build_batch(spec, chunk.vehicle, padded)
            check_delays(args[0], spec.config)
            counter.active = True
            if chunk.vehicle not in programs:
                t0 = time.perf_counter()
                programs[chunk.vehicle] = _sharded_program(spec, args, devices)
                compile_s += time.perf_counter() - t0
            program, sharding = programs[chunk.vehicle]
            metrics = jax.tree.map(np.asarray, program(*jax.device_put(args, sharding)))
            counter.active = False
            n = len(rows)
            metrics = jax.tree.map(lambda x: x[:n], metrics)
            recs = _csv_rows(spec, chunk.vehicle, rows, {k: v[:n] for k, v in plant.items()},
                             tuple(x[:n] for x in labels), metrics)
            buf = io.StringIO()
            writer = csv.DictWriter(buf, fieldnames=csv_columns(spec), lineterminator="\n")
            writer.writeheader()
            writer.writerows(recs)
            atomic_write(_chunk_path(out_dir, chunk), buf.getvalue())
            bar.update(n)
    finally:
        counter.active = False
        bar.close()
    wall = time.perf_counter() - t_start
    if stop_after_chunks is not None and len(todo) > stop_after_chunks:
        return {"complete": False}
    run = {"wall_s": wall, "compile_s": compile_s, "compilations": counter.count - compile_before,
           "programs": len(programs), "rollouts": sum(c.stop - c.start for c in todo)}
    done_path = os.path.join(out_dir, f"done_{pid}.json")
    if os.path.exists(done_path):            # a resumed run adds to what the earlier runs did
        with open(done_path) as f:
            earlier = json.load(f)
        run = {k: earlier.get(k, 0) + v for k, v in run.items()}
        run["resumed_runs"] = earlier.get("resumed_runs", 0) + 1
    atomic_write(done_path, json.dumps(run))
    if pid != 0:
        return {"complete": True}
    _wait_for_processes(out_dir, nproc, chunks)
    return finalize(spec, out_dir, chunks, nproc)


def _warn_infeasible(spec: SweepSpec, vehicle: Vehicle):
    """Warn when the sweep's most aggressive path needs more thrust than the vehicle has."""
    import warnings

    for family in spec.trajectories:
        leaves = family_leaves(family, **{a: v for a, v in spec.points.items()
                                          if AXES[a][0] == "trajectory"})
        leaves = {k: np.broadcast_to(v, (spec.n_points,) + v.shape[-1:]) for k, v in
                  leaves.items()}
        # The most aggressive point: the largest amplitude·ω².
        k = int(np.argmax(np.max(leaves["amplitude"] * leaves["omega"] ** 2, axis=1)))
        worst = peak_thrust_to_weight(Trajectory(**{n: v[k] for n, v in leaves.items()}),
                                      min(spec.config.duration, 20.0))
        if worst > float(vehicle.thrust_to_weight):
            warnings.warn(f"{family}: the most aggressive path needs a peak thrust-to-weight of "
                          f"{worst:.2f}, above the {vehicle.name}'s "
                          f"{float(vehicle.thrust_to_weight):.2f}: its rotors will saturate",
                          stacklevel=3)


def _wait_for_processes(out_dir, nproc, chunks, timeout_s=3600.0):
    t0 = time.perf_counter()
    while True:
        missing = [p for p in range(nproc)
                   if not os.path.exists(os.path.join(out_dir, f"done_{p}.json"))]
        if not missing and all(os.path.exists(_chunk_path(out_dir, c)) for c in chunks):
            return
        if time.perf_counter() - t0 > timeout_s:
            raise DcjaxError(f"processes {missing} did not finish within {timeout_s:g} s")
        time.sleep(0.2)


def read_results(out_dir: str, chunks) -> list[dict]:
    rows = []
    for c in chunks:
        with open(_chunk_path(out_dir, c)) as f:
            rows.extend(csv.DictReader(f))
    return sorted(rows, key=lambda r: int(r["index"]))


def summarize(spec: SweepSpec, rows) -> list[dict]:
    """Per vehicle × trajectory × controller: counts, diverged excluded from the statistics."""
    groups = {}
    for r in rows:
        groups.setdefault((r["vehicle"], r["trajectory"], r["controller"]), []).append(r)
    out = []
    for (v, t, c), rs in sorted(groups.items()):
        ok = [float(r["rmse_m"]) for r in rs if r["diverged"] == "false"]
        out.append({"vehicle": v, "trajectory": t, "controller": c, "rollouts": len(rs),
                    "diverged": len(rs) - len(ok), "excluded_from_stats": len(rs) - len(ok),
                    "mean_rmse_m": float(np.mean(ok)) if ok else None,
                    "median_rmse_m": float(np.median(ok)) if ok else None,
                    "p95_rmse_m": float(np.percentile(ok, 95)) if ok else None})
    return out


def finalize(spec: SweepSpec, out_dir: str, chunks, nproc: int = 1) -> dict:
    """Merge the chunks into results.csv, write meta.json and the plots."""
    from dcjax import __version__

    rows = read_results(out_dir, chunks)
    if len(rows) != spec.n_rollouts or len({r["index"] for r in rows}) != spec.n_rollouts:
        raise DcjaxError(f"{out_dir}: expected {spec.n_rollouts} rows, found {len(rows)}")
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=csv_columns(spec), lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    atomic_write(os.path.join(out_dir, "results.csv"), buf.getvalue())
    runs = []
    for p in range(nproc):
        with open(os.path.join(out_dir, f"done_{p}.json")) as f:
            runs.append(json.load(f))
    wall = max(r["wall_s"] for r in runs)
    done_now = sum(r["rollouts"] for r in runs)
    steps = loop_structure(PRESETS[spec.vehicles[0]](), spec.config).n_steps
    meta = {
        "name": spec.name, "config": spec.raw, "sim_config": dataclasses.asdict(spec.config),
        "dcjax_version": __version__, "jax_version": jax.__version__,
        "devices": [str(d.device_kind) for d in jax.local_devices()],
        # rollouts_run, wall_s, compile_s: summed over the runs that finished (a run killed
        # mid-sweep keeps its finished chunks but cannot record its time)
        "processes": nproc, "rollouts": spec.n_rollouts, "rollouts_run": done_now,
        "resumed_runs": max(r.get("resumed_runs", 0) for r in runs),
        "physics_steps_per_rollout": steps, "chunk_size": chunks[0].stop - chunks[0].start,
        "chunks": len(chunks), "wall_s": wall, "compile_s": max(r["compile_s"] for r in runs),
        "xla_compilations": sum(r["compilations"] for r in runs),
        "compiled_programs": sum(r["programs"] for r in runs),
        "static_structures": len(spec.vehicles),
        "rollout_steps_per_s": (done_now * steps / max(wall - max(r["compile_s"] for r in runs),
                                                       1e-9)) if done_now else None,
        "diverged": sum(r["diverged"] == "true" for r in rows),
        "summary": summarize(spec, rows),
    }
    atomic_write(os.path.join(out_dir, "meta.json"), json.dumps(meta, indent=1))
    from dcjax.sweep_plots import make_plots

    make_plots(spec, rows, out_dir)
    return meta


class _NoBar:
    def update(self, n):
        pass

    def close(self):
        pass


def _progress_bar(total, initial, enabled, desc):
    if not enabled:
        return _NoBar()
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, desc=desc, unit="rollout", smoothing=0.1)


def run_sweep_file(path: str, out_dir: str | None = None, resume: bool = False,
                   progress: bool = True, chunk_size: int | None = None) -> dict:
    """The `dcjax sweep` command: load, run, print a summary."""
    spec = load_sweep(path)
    out_dir = out_dir or os.path.join("results", spec.name)
    meta = run_sweep(spec, out_dir, resume=resume, progress=progress, chunk_size=chunk_size)
    if jax.process_index() == 0:
        rate = meta["rollout_steps_per_s"]
        print(f"{meta['rollouts']} rollouts ({meta['diverged']} diverged) in {meta['wall_s']:.1f} s "
              f"(compile {meta['compile_s']:.1f} s, {meta['xla_compilations']} XLA compilations); "
              + (f"{rate:.3g} rollout-steps/s; " if rate else "") + f"wrote {out_dir}/")
    return meta
