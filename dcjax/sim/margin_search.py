"""The delay-margin search of `dcjax margin` (docs/margin.md): for every controller × path of
one vehicle, the largest Δ_f alone, Δ_η alone and delay scale (Δ_f, Δ_η and 1/λ_η together)
whose rollout stays within an RMSE budget and does not diverge, found on a lattice of the
resolution (0.5 ms, 0.05): a coarse scan of `coarse_points` lattice points finds the first
point out of budget, a batched bisection — every row advancing together, one compiled program
per vehicle — narrows the bracket to one lattice step, and a confirming pass flies the lattice
points the bisection skipped between the last passing coarse point and the margin. So a
reported margin m is within budget, every lattice point of its coarse interval below it is
too, and m + one step is not (the first crossing). Error need not be monotone in delay: a row
whose later points come back within budget is flagged `recovers`.
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np

from dcjax.errors import DcjaxError
from dcjax.model.controllers import controller, known_compensation
from dcjax.model.trajectory import make_trajectory
from dcjax.model.vehicle import Vehicle, scale_delays
from dcjax.sim import runner
from dcjax.sim.clock import SimConfig, capacities_for_all, check_delays, with_plant_terms
from dcjax.sim.closed_loop import stack

KINDS = ("position_delay", "mixer_delay", "delay_scale")
UNITS = {"position_delay": "s", "mixer_delay": "s", "delay_scale": ""}
RESOLUTION = {"position_delay": 0.0005, "mixer_delay": 0.0005, "delay_scale": 0.05}

@dataclasses.dataclass(frozen=True)
class MarginSpec:
    """A margin search, as `dcjax.commands.margin.parse_margin` reads it from a config: the
    vehicles, controllers and paths (each with `.leaves()` and `.label`), which margins, the
    RMSE budget, nominal or plant-known compensation, the lattices and the static settings."""

    name: str
    vehicle_of: dict            # label → Vehicle
    controllers: tuple
    paths: tuple                # PathSpec
    kinds: tuple
    budget_m: float
    compensators: str
    lattices: dict              # kind → (low, step, n_steps): values low + i·step, i = 0..n
    coarse_points: int
    config: SimConfig
    fixed_capacity: bool        # the user set the ring-buffer capacities
    raw: dict


def plant_at(base: Vehicle, kind: str, value) -> Vehicle:
    """The plant with one margin variable set to `value` (arrays broadcast over a batch)."""
    if kind == "delay_scale":
        return scale_delays(base, value)
    return dataclasses.replace(base, **{kind: value})


def _top_plants(spec: MarginSpec, vehicle: Vehicle) -> Vehicle:
    """The plants at the top of every searched range, stacked (for the buffer sizes)."""
    tops = [plant_at(vehicle, k, np.asarray(lo + step * n, np.float64))
            for k, (lo, step, n) in spec.lattices.items()]
    return stack([jax.tree.map(lambda x: np.asarray(x, np.float64), p) for p in tops])


def vehicle_config(spec: MarginSpec, vehicle: Vehicle) -> SimConfig:
    """The SimConfig for one vehicle: buffers sized to the ranges, or the user's buffers
    checked against them (a range beyond them names the capacity to raise)."""
    tops = _top_plants(spec, vehicle)
    if spec.fixed_capacity:
        config = with_plant_terms(tops, spec.config)
        try:
            check_delays(tops, config)
        except DcjaxError as exc:
            raise DcjaxError(f"the search range for {vehicle.name} reaches beyond the ring "
                             f"buffers: {exc}") from None
        return config
    return capacities_for_all(tops, spec.config)


@dataclasses.dataclass(frozen=True)
class Row:
    controller: str
    path: int                 # index into spec.paths
    kind: str


def _flown(spec: MarginSpec, vehicle: Vehicle, rows, values):
    """(vehicles, controllers, trajectories), one rollout per (row, value), built vectorised
    (a nominal row has kind "": the vehicle as it is)."""
    dtype = spec.config.jnp_dtype
    n = len(rows)
    values = np.asarray(values, np.float64)
    kinds = np.array([r.kind for r in rows])
    plants = runner.broadcast_rows(jax.tree.map(lambda x: np.asarray(x, np.float64), vehicle), n)
    plants = scale_delays(dataclasses.replace(
        plants,
        position_delay=np.where(kinds == "position_delay", values, plants.position_delay),
        mixer_delay=np.where(kinds == "mixer_delay", values, plants.mixer_delay)),
        np.where(kinds == "delay_scale", values, 1.0))
    plants = jax.tree.map(lambda x: np.asarray(x, dtype), plants)
    nominal = stack([controller(c, vehicle, dtype=dtype) for c in spec.controllers])
    ctrl_idx = np.array([spec.controllers.index(r.controller) for r in rows])
    ctrls = jax.tree.map(lambda x: np.asarray(x)[ctrl_idx], nominal)
    if spec.compensators == "known":
        ctrls = jax.tree.map(np.asarray, jax.vmap(known_compensation)(ctrls, plants))
    paths = stack([make_trajectory(**p.leaves(), dtype=dtype) for p in spec.paths])
    trajs = jax.tree.map(lambda x: np.asarray(x)[np.array([r.path for r in rows])], paths)
    return plants, ctrls, trajs


def _within(spec, metrics):
    """The budget: not diverged (Metrics.diverged, the one rule) and RMSE <= budget."""
    return ~np.asarray(metrics.diverged) & (np.asarray(metrics.rmse) <= spec.budget_m)


def search_vehicle(spec: MarginSpec, vehicle: Vehicle, on_done=None, devices=None) -> list:
    """All margins of one vehicle: coarse scan, batched bisection, confirming pass. Returns
    records; the RMSE reported at the margin and at the crossing are those of the rollouts
    the search flew there."""
    config = vehicle_config(spec, vehicle)
    rows = [Row(c, p, k) for k in spec.kinds for c in spec.controllers
            for p in range(len(spec.paths))]
    n = len(rows)

    def fly(rows_, values):
        args = _flown(spec, vehicle, rows_, values)
        return runner.run_batch(*args, config, devices=devices, chunk_size=n, pad_to=n,
                                on_done=on_done)

    def value(row, i):
        low, step, _ = spec.lattices[row.kind]
        return low + step * i

    rmse_at = [{} for _ in rows]          # row → {lattice index: RMSE}, every point flown

    def fly_points(points):
        """Fly (row, lattice index) pairs; record their RMSE; return which are in budget."""
        m = fly([rows[k] for k, _ in points], [value(rows[k], i) for k, i in points])
        for (k, i), r in zip(points, m.rmse):
            rmse_at[k][i] = float(r)
        return _within(spec, m)

    nominal_rows = [Row(c, p, "") for c in spec.controllers for p in range(len(spec.paths))]
    nominal = fly(nominal_rows, [0.0] * len(nominal_rows))
    coarse_idx = {k: np.unique(np.round(np.linspace(0, spec.lattices[k][2],
                                                    spec.coarse_points)).astype(int))
                  for k in spec.kinds}
    # Coarse scan: every row at every coarse lattice point (one batch of n per point column).
    width = max(len(v) for v in coarse_idx.values())
    ok = np.ones((n, width), bool)
    for j in range(width):
        ok[:, j] = fly_points([(k, coarse_idx[r.kind][min(j, len(coarse_idx[r.kind]) - 1)])
                               for k, r in enumerate(rows)])
    good, bad, recovers, censored = np.zeros(n, int), np.zeros(n, int), np.zeros(n, bool), \
        [None] * n
    for k, r in enumerate(rows):
        pts = coarse_idx[r.kind]
        flags = ok[k, :len(pts)]
        fails = np.nonzero(~flags)[0]
        if len(fails) == 0:
            good[k], bad[k], censored[k] = pts[-1], pts[-1], "above_range"
        elif fails[0] == 0:
            good[k], bad[k], censored[k] = -1, 0, "below_range"
        else:
            good[k], bad[k] = pts[fails[0] - 1], pts[fails[0]]
            recovers[k] = bool(np.any(flags[fails[0]:]))
    coarse_good = good.copy()
    # Bisection: rows whose bracket is wider than one step advance together.
    rounds = 0
    while True:
        open_rows = [k for k in range(n) if censored[k] is None and bad[k] - good[k] > 1]
        if not open_rows:
            break
        mids = [(good[k] + bad[k]) // 2 for k in open_rows]
        for k, i, inside in zip(open_rows, mids, fly_points(list(zip(open_rows, mids)))):
            if inside:
                good[k] = i
            else:
                bad[k] = i
        rounds += 1
    # Confirm the first crossing: fly every lattice point between the last passing coarse
    # point and the margin (the bisection skipped some); near a stability edge the error need
    # not be monotone, and a failing point there moves the margin below it.
    todo = [(k, i) for k in range(n) if censored[k] is None
            for i in range(coarse_good[k] + 1, good[k])]
    if todo:
        for (k, i), inside in zip(todo, fly_points(todo)):
            if not inside and i <= good[k]:
                good[k], bad[k], recovers[k] = i - 1, i, True
    nom_of = {(r.controller, r.path): k for k, r in enumerate(nominal_rows)}
    records = []
    for k, r in enumerate(rows):
        low, step, n_steps = spec.lattices[r.kind]
        nk = nom_of[(r.controller, r.path)]
        records.append({
            "vehicle": None, "controller": r.controller, "trajectory": spec.paths[r.path].label,
            "margin": r.kind, "unit": UNITS[r.kind],
            "value": None if censored[k] == "below_range" else value(r, good[k]),
            "first_crossing": None if censored[k] == "above_range" else value(r, bad[k]),
            "censored": censored[k], "recovers": bool(recovers[k]),
            "rmse_at_margin_m": (None if censored[k] == "below_range"
                                 else rmse_at[k][good[k]]),
            "rmse_at_crossing_m": (None if censored[k] == "above_range"
                                   else rmse_at[k][bad[k]]),
            "nominal_value": (1.0 if r.kind == "delay_scale" else float(getattr(vehicle, r.kind))),
            "nominal_rmse_m": float(nominal.rmse[nk]),
            "nominal_diverged": bool(nominal.diverged[nk]),
            "resolution": step, "range": [low, low + step * n_steps],
            "bisection_rounds": rounds})
    return records
