"""`dcjax sweep`: many rollouts from a TOML config, vmapped in chunks and sharded over devices.

A config names vehicles, controllers, trajectory families and axes (SI units). Grid axes form
a cartesian product; random axes are sampled with a seeded generator; both combine. Rows are
enumerated and chunked by `dcjax.sim.sweep_grid` (chunks never mix vehicles, whose loop rates
are their static structure), which also builds each chunk's batch. Each chunk runs as one compiled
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
import os
import time

import jax
import numpy as np

from dcjax.commands.config import (
    SIM_KEYS,
    parse_controllers,
    parse_grid_axis,
    parse_int,
    parse_name,
    parse_paths,
    parse_range,
    parse_sim_config,
    parse_vehicles,
)
from dcjax.commands.outputs import (
    Progress,
    atomic_write,
    config_name,
    provenance,
    read_toml,
    writable_folder,
)
from dcjax.commands.sizing import DEFAULT_MAX_MEMORY_GB, check_size, forward_size, grid_rollouts
from dcjax.commands.vehicle_file import vehicle_toml
from dcjax.errors import DcjaxError, check_choice, check_keys
from dcjax.model.trajectory import Trajectory, peak_thrust_to_weight
from dcjax.model.vehicle import Vehicle
from dcjax.sim import runner
from dcjax.sim.api import batch_summary
from dcjax.sim.clock import loop_structure
from dcjax.sim.closed_loop import Metrics
from dcjax.sim.sweep_grid import (
    AXES,
    Chunk,
    SweepSpec,
    build_batch,
    chunk_rows,
    plan_chunks,
    sweep_config,
)

POSITIVE_AXES = {"delay_scale", "motor_gain", "comp_lambda_f_xy", "comp_lambda_f_z",
                 "comp_lambda_eta", "radius", "width", "period", "size_scale", "speed_scale"}
TOP_KEYS = {"name", "vehicles", "controllers", "trajectories", "seed", "compensators",
            "chunk_size", "grid", "random", "description"} | set(SIM_KEYS)
PLANT_COLUMNS = ("plant_mass", "plant_position_delay", "plant_mixer_delay", "plant_motor_gain")
RESULT_COLUMNS = ("rmse_m", "max_err_m", "diverged", "diverged_at_s")
DEFAULT_CHUNK = 1024


def parse_sweep(raw: dict, name: str = "sweep", config_dir: str = ".",
                max_memory_gb: float = DEFAULT_MAX_MEMORY_GB) -> SweepSpec:
    """Validate a sweep config (a dict as read from TOML). Raises DcjaxError, also when the
    sweep's estimated memory exceeds `max_memory_gb` (counted before the grid is built)."""
    check_keys("the sweep config", raw, TOP_KEYS)
    vehicle_of = parse_vehicles("vehicles", raw.get("vehicles", ["crazyflie"]), config_dir)
    controllers = parse_controllers("controllers", raw.get("controllers", "all"))
    trajectories = parse_paths("trajectories", raw.get("trajectories", ["figure8"]))
    compensators = check_choice("compensators", raw.get("compensators", "known"),
                                ("known", "nominal"))
    seed = parse_int("seed", raw.get("seed", 0))
    chunk = parse_int("chunk_size", raw.get("chunk_size", DEFAULT_CHUNK), minimum=1)

    grid = raw.get("grid", {})
    random = dict(raw.get("random", {}))
    if not isinstance(grid, dict) or not isinstance(random, dict):
        raise DcjaxError("[grid] and [random] must be tables")
    samples = random.pop("samples", None)
    if random:
        samples = parse_int("random.samples", samples, minimum=1)
    elif samples is not None:
        raise DcjaxError("[random] has samples but no axis to draw")
    check_keys("[grid]", grid, AXES)
    check_keys("[random]", random, AXES)
    both = set(grid) & set(random)
    if both:
        raise DcjaxError(f"axis {sorted(both)[0]!r} is in both [grid] and [random]")
    families = {p.family for p in trajectories}
    for axis in list(grid) + list(random):
        only = AXES[axis][2]
        if only and not families <= set(only):
            raise DcjaxError(f"axis {axis!r} applies only to {list(only)}, but the sweep "
                             f"flies {sorted(families)}: use size_scale or sweep that family")

    grid_values = {a: parse_grid_axis(f"grid.{a}", s) for a, s in grid.items()}
    sim = parse_sim_config(raw)
    n_rollouts = grid_rollouts([len(v) for v in grid_values.values()], samples,
                               len(vehicle_of) * len(trajectories) * len(controllers))
    check_size(f"the sweep {str(raw.get('name', name))!r}",
               forward_size(n_rollouts, chunk, sim.dtype), max_memory_gb)
    mesh = np.meshgrid(*grid_values.values(), indexing="ij") if grid_values else []
    points = {a: m.ravel() for a, m in zip(grid_values, mesh)}
    n_grid = len(next(iter(points.values()))) if points else 1
    if random:
        rng = np.random.default_rng(seed)
        draws = {a: parse_range(f"random.{a}", s, minimum=0.0, positive=a in POSITIVE_AXES,
                                unit=AXES[a][1]).sample(samples, rng)
                 for a, s in sorted(random.items())}
        points = {a: np.repeat(v, samples) for a, v in points.items()}
        points.update({a: np.tile(v, n_grid) for a, v in draws.items()})
    for axis, values in points.items():
        if axis in POSITIVE_AXES and np.any(values <= 0):
            raise DcjaxError(f"axis {axis!r} must be > 0 {AXES[axis][1]}, got "
                             f"{float(values.min()):g}")
        if np.any(values < 0):
            raise DcjaxError(f"axis {axis!r} must be >= 0 {AXES[axis][1]}, got "
                             f"{float(values.min()):g}")
    config = sweep_config(vehicle_of, points, sim)
    return SweepSpec(name=parse_name(raw, name), vehicles=tuple(vehicle_of),
                     vehicle_of=vehicle_of, controllers=controllers, trajectories=trajectories,
                     axes=tuple(points), points=points, compensators=compensators,
                     config=config, chunk_size=chunk, raw=raw)


def load_sweep(path: str, max_memory_gb: float = DEFAULT_MAX_MEMORY_GB) -> SweepSpec:
    """Read and validate a sweep TOML file."""
    return parse_sweep(read_toml(path, "sweep"), name=config_name(path),
                       config_dir=os.path.dirname(os.path.abspath(path)),
                       max_memory_gb=max_memory_gb)


def _csv_rows(spec, vname, rows, plant, labels, metrics):
    traj_idx, ctrl_idx, point_idx = labels
    out = []
    for k, row in enumerate(rows):
        rec = {"index": int(row), "vehicle": vname, "controller": spec.controllers[ctrl_idx[k]],
               "trajectory": spec.trajectories[traj_idx[k]].label}
        for axis in spec.axes:
            rec[axis] = repr(float(spec.points[axis][point_idx[k]]))
        for column in PLANT_COLUMNS:
            rec[column] = repr(float(plant[column.removeprefix("plant_")][k]))
        rmse, max_err = float(metrics.rmse[k]), float(metrics.max_err[k])
        diverged = bool(metrics.diverged[k])       # the one rule: Metrics.diverged
        rec.update(rmse_m=repr(rmse), max_err_m=repr(max_err), diverged=str(diverged).lower(),
                   diverged_at_s=repr(float(metrics.diverged_at[k])) if diverged else "")
        out.append(rec)
    return out


def csv_columns(spec: SweepSpec):
    return (("index", "vehicle", "controller", "trajectory") + spec.axes + PLANT_COLUMNS
            + RESULT_COLUMNS)


def _chunk_path(out_dir, chunk: Chunk):
    return os.path.join(out_dir, "chunks", f"chunk_{chunk.index:06d}.csv")


def spec_fingerprint(spec: SweepSpec, chunks) -> str:
    """What a resumed sweep must share with the run it finishes: the config, the chunking and
    the vehicles' values (a vehicle file edited between runs is a different sweep)."""
    payload = json.dumps({"raw": spec.raw, "chunks": [dataclasses.astuple(c) for c in chunks],
                          "config": dataclasses.asdict(spec.config),
                          "vehicles": {k: vehicle_toml(v) for k, v in spec.vehicle_of.items()}},
                         sort_keys=True, default=str)
    return hashlib.sha256(payload.encode()).hexdigest()[:16]


class _CompileCounter:
    """Counts XLA backend compilations of the rollout programs while active (JAX's monitoring
    events name the function compiled; the small helper programs a process compiles once, the
    first time it reshards or converts a batch, are not the sweep's)."""

    def __init__(self):
        self.count = 0
        self.active = False
        jax.monitoring.register_event_duration_secs_listener(self._on_event)

    def _on_event(self, name, _duration, **kw):
        if (self.active and name == "/jax/core/compile/backend_compile_duration"
                and kw.get("fun_name", "jit(rollout").startswith("jit(rollout")):
            self.count += 1


_COUNTER: _CompileCounter | None = None


def _compile_counter() -> _CompileCounter:
    global _COUNTER
    if _COUNTER is None:
        _COUNTER = _CompileCounter()
    return _COUNTER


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
    for vehicle in spec.vehicle_of.values():
        _warn_infeasible(spec, vehicle)

    mine = [c for c in chunks if c.index % nproc == pid]
    todo = [c for c in mine if not os.path.exists(_chunk_path(out_dir, c))]
    counter = _compile_counter()   # counts compilations of the rollout programs only
    compile_before = counter.count
    bar = Progress(progress).bar(f"sweep {spec.name}", total=spec.n_rollouts, initial=sum(
        c.stop - c.start for c in chunks) - sum(c.stop - c.start for c in todo))
    programs, compile_s, t_start = set(), 0.0, time.perf_counter()
    size = chunk_rows(spec, len(devices))
    try:
        for n_done, chunk in enumerate(todo):
            if stop_after_chunks is not None and n_done >= stop_after_chunks:
                break
            rows = np.arange(chunk.start, chunk.stop)
            args, plant, labels = build_batch(spec, chunk.vehicle, rows)
            counter.active = True
            t0 = time.perf_counter()
            metrics = runner.run_batch(*args, spec.config, devices=devices, pad_to=size)
            if chunk.vehicle not in programs:      # the first chunk of a vehicle compiles
                programs.add(chunk.vehicle)
                compile_s += time.perf_counter() - t0
            counter.active = False
            recs = _csv_rows(spec, chunk.vehicle, rows, plant, labels, metrics)
            buf = io.StringIO()
            writer = csv.DictWriter(buf, fieldnames=csv_columns(spec), lineterminator="\n")
            writer.writeheader()
            writer.writerows(recs)
            atomic_write(_chunk_path(out_dir, chunk), buf.getvalue())
            bar.update(len(rows))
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

    for path in spec.trajectories:
        leaves = path.leaves(**{a: v for a, v in spec.points.items()
                                if AXES[a][0] == "trajectory"})
        leaves = {k: np.broadcast_to(v, (spec.n_points,) + v.shape[-1:]) for k, v in
                  leaves.items()}
        # The most aggressive point: the largest amplitude·ω².
        k = int(np.argmax(np.max(leaves["amplitude"] * leaves["omega"] ** 2, axis=1)))
        worst = peak_thrust_to_weight(Trajectory(**{n: v[k] for n, v in leaves.items()}),
                                      min(spec.config.duration, 20.0))
        if worst > float(vehicle.thrust_to_weight):
            warnings.warn(f"{path.label}: the most aggressive path needs a peak thrust-to-weight of "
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


def summarize(rows) -> list[dict]:
    """Per vehicle × trajectory × controller: `batch_summary` of its rows (diverged rollouts
    counted and kept out of every statistic)."""
    groups = {}
    for r in rows:
        groups.setdefault((r["vehicle"], r["trajectory"], r["controller"]), []).append(r)
    out = []
    for (v, t, c), rs in sorted(groups.items()):
        metrics = Metrics(rmse=np.array([float(r["rmse_m"]) for r in rs]),
                          max_err=np.array([float(r["max_err_m"]) for r in rs]),
                          diverged=np.array([r["diverged"] == "true" for r in rs]),
                          diverged_at=np.zeros(len(rs)))
        out.append({"vehicle": v, "trajectory": t, "controller": c, **batch_summary(metrics)})
    return out


def finalize(spec: SweepSpec, out_dir: str, chunks, nproc: int = 1) -> dict:
    """Merge the chunks into results.csv, write meta.json and the plots."""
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
    steps = loop_structure(spec.vehicle_of[spec.vehicles[0]], spec.config).n_steps
    meta = {
        "name": spec.name, "provenance": provenance(spec.raw, "sweep"), "config": spec.raw,
        "sim_config": dataclasses.asdict(spec.config),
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
        "summary": summarize(rows),
    }
    atomic_write(os.path.join(out_dir, "meta.json"), json.dumps(meta, indent=1))
    from dcjax.commands.sweep_plots import make_plots

    make_plots(spec, rows, out_dir)
    return meta


def run_sweep_file(path: str, out_dir: str | None = None, resume: bool = False,
                   progress: bool = True, chunk_size: int | None = None,
                   max_memory_gb: float = DEFAULT_MAX_MEMORY_GB) -> dict:
    """The `dcjax sweep` command: load, run, print a summary."""
    spec = load_sweep(path, max_memory_gb)
    out_dir = writable_folder(out_dir or os.path.join("results", spec.name))
    meta = run_sweep(spec, out_dir, resume=resume, progress=progress, chunk_size=chunk_size)
    if jax.process_index() == 0:
        rate = meta["rollout_steps_per_s"]
        print(f"{meta['rollouts']} rollouts ({meta['diverged']} diverged) in {meta['wall_s']:.1f} s "
              f"(compile {meta['compile_s']:.1f} s, {meta['xla_compilations']} XLA compilations); "
              + (f"{rate:.3g} rollout-steps/s; " if rate else "") + f"wrote {out_dir}/")
    return meta
