"""A sweep's rollouts (docs/sweep.md): rows enumerated vehicle → trajectory → controller →
point, cut into fixed-size chunks that never mix vehicles (a vehicle's loop rates are its
static structure), and each chunk's batch of (Vehicle, Controller, Trajectory) built from the
swept points, vectorised. `dcjax sweep` parses a config into a `SweepSpec`, flies the chunks
and writes them.
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np

from dcjax.model.controllers import controller, known_compensation
from dcjax.model.trajectory import Trajectory
from dcjax.model.vehicle import scale_delays
from dcjax.sim import runner
from dcjax.sim.clock import SimConfig, capacities_for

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

@dataclasses.dataclass(frozen=True)
class SweepSpec:
    """A sweep, as `dcjax.commands.sweep.parse_sweep` reads and validates it from a config."""

    name: str
    vehicles: tuple             # labels, as written in the config (preset names or files)
    vehicle_of: dict            # label → Vehicle
    controllers: tuple
    trajectories: tuple         # PathSpec per entry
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


def sweep_config(vehicle_of, points, config: SimConfig) -> SimConfig:
    """SimConfig with ring buffers sized for the longest delay in the sweep (static: one value
    for the whole sweep, so it never recompiles between chunks)."""
    scale = float(np.max(points.get("delay_scale", [1.0])))
    for veh in vehicle_of.values():
        longest = scale_delays(dataclasses.replace(veh, **{
            k: float(np.max(points.get(k, [float(getattr(veh, k))])))
            for k in ("position_delay", "mixer_delay")}), scale)
        config = capacities_for(veh, config, float(longest.position_delay),
                                float(longest.mixer_delay))
    return config


@dataclasses.dataclass(frozen=True)
class Chunk:
    index: int
    vehicle: str
    start: int          # first global row
    stop: int


def chunk_rows(spec: SweepSpec, n_devices: int = 1) -> int:
    """Rollouts per compiled call: each vehicle's rows up to `chunk_size`, padded to the
    runner's bucket (`runner.bucket_size`), so sweeps of nearby lengths share a program."""
    return runner.bucket_size(spec.n_rollouts // len(spec.vehicles), n_devices, spec.chunk_size)


def plan_chunks(spec: SweepSpec, n_devices: int = 1) -> list[Chunk]:
    """Fixed chunks of at most `chunk_rows` rows that never cross a vehicle boundary; the
    runner pads each to `chunk_rows` (the last, or only, shorter chunk of a vehicle)."""
    size = chunk_rows(spec, n_devices)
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
    base = jax.tree.map(lambda x: np.asarray(x, dtype), spec.vehicle_of[vname])
    swept = {k: pts.get(k, np.full(n, float(getattr(base, k))))
             for k in ("position_delay", "mixer_delay", "motor_gain")}
    vehicles = scale_delays(dataclasses.replace(runner.broadcast_rows(base, n), **swept),
                            pts.get("delay_scale", np.ones(n)))
    plant = {k: getattr(vehicles, k) for k in swept}
    plant["mass"] = vehicles.mass           # not swept, but a vehicle file's rows must say it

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
    for f, path in enumerate(spec.trajectories):
        sel = traj_idx == f
        fam = path.leaves(**{a: v[sel] for a, v in pts.items() if AXES[a][0] == "trajectory"})
        for k in leaves:
            leaves[k][sel] = fam[k]
    trajs = Trajectory(**leaves)
    cast = lambda tree: jax.tree.map(lambda x: np.asarray(x, dtype), tree)  # noqa: E731
    return (cast(vehicles), cast(ctrls), cast(trajs)), plant, (traj_idx, ctrl_idx, point_idx)
