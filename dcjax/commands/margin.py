"""`dcjax margin`: how much latency each controller tolerates on a vehicle.

For every vehicle × controller × path it finds three margins: the largest Δ_f alone, the largest
Δ_η alone, and the largest delay scale (Δ_f, Δ_η and 1/λ_η together), such that the rollout's
RMSE stays within a budget and it does not diverge. The search runs on a lattice of the
resolution (0.5 ms, 0.05): a coarse scan of `coarse_points` lattice points finds the first
point out of budget, then a batched bisection — every row advancing together, one compiled
program per vehicle — narrows the bracket to one lattice step, and a confirming pass flies the
lattice points the bisection skipped between the last passing coarse point and the margin. So
a reported margin m is within budget, every lattice point of its coarse interval below it is
too, and m + one step is not (the first crossing). Error need not be monotone in delay
(saturation can make a loop recover, and near a stability edge divergence comes and goes):
a row whose later points come back within budget is flagged `recovers`.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time

import jax
import numpy as np

from dcjax.commands.config import (
    SIM_KEYS,
    parse_controllers,
    parse_int,
    parse_name,
    parse_names,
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
    pyplot,
    read_toml,
    replaced_folder,
    save_figure,
    writable_folder,
)
from dcjax.commands.sizing import DEFAULT_MAX_MEMORY_GB, Size, check_size, forward_size
from dcjax.errors import DcjaxError, check_choice, check_keys, check_number
from dcjax.model.controllers import CONTROLLER_LABELS, controller, known_compensation
from dcjax.model.trajectory import make_trajectory
from dcjax.model.vehicle import Vehicle, scale_delays
from dcjax.sim import runner
from dcjax.sim.clock import SimConfig, capacities_for_all, check_delays, with_plant_terms
from dcjax.sim.closed_loop import stack

KINDS = ("position_delay", "mixer_delay", "delay_scale")
UNITS = {"position_delay": "s", "mixer_delay": "s", "delay_scale": ""}
RESOLUTION = {"position_delay": 0.0005, "mixer_delay": 0.0005, "delay_scale": 0.05}
DEFAULT_RANGES = {"position_delay": (0.0, 0.2), "mixer_delay": (0.0, 0.05),
                  "delay_scale": (0.05, 8.0)}
TOP_KEYS = ({"name", "description", "vehicles", "controllers", "trajectories", "budget_cm",
             "compensators", "margins", "ranges", "coarse_points", "position_delay_capacity",
             "mixer_delay_capacity"} | set(SIM_KEYS))


@dataclasses.dataclass(frozen=True)
class MarginSpec:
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


def _lattice(kind, low, high):
    step = RESOLUTION[kind]
    n = int(math.floor((high - low) / step + 1e-9))
    if n < 1:
        raise DcjaxError(f"ranges.{kind}: the range [{low:g}, {high:g}] must span at least one "
                         f"step of the resolution {step:g}")
    return (low, step, n)


def parse_margin(raw: dict, name: str = "margin", config_dir: str = ".") -> MarginSpec:
    """Validate a margin config (a dict as read from TOML, or built from the CLI flags)."""
    check_keys("the margin config", raw, TOP_KEYS)
    vehicle_of = parse_vehicles("vehicles", raw.get("vehicles", ["crazyflie", "intel_aero"]),
                                config_dir)
    controllers = parse_controllers("controllers", raw.get("controllers", "all"))
    paths = parse_paths("trajectories", raw.get("trajectories", ["circle", "figure8"]))
    kinds = parse_names("margins", raw.get("margins", "all"), KINDS)
    budget_cm = check_number("budget_cm", raw.get("budget_cm", 5.0))
    if budget_cm <= 0:
        raise DcjaxError(f"budget_cm must be > 0 cm, got {budget_cm:g}")
    compensators = check_choice("compensators", raw.get("compensators", "known"),
                                ("known", "nominal"))
    coarse = parse_int("coarse_points", raw.get("coarse_points", 33), minimum=3)
    ranges = raw.get("ranges", {})
    if not isinstance(ranges, dict):
        raise DcjaxError(f"[ranges] must be a table, got {ranges!r}")
    check_keys("[ranges]", ranges, KINDS)
    lattices = {}
    for kind in kinds:
        if kind in ranges:
            r = parse_range(f"ranges.{kind}", ranges[kind], minimum=0.0,
                            positive=kind == "delay_scale", unit=UNITS[kind])
            low, high = r.low, r.high
        else:
            low, high = DEFAULT_RANGES[kind]
        lattices[kind] = _lattice(kind, low, high)
    caps = {k: parse_int(k, raw[k], minimum=2) for k in ("position_delay_capacity",
                                                          "mixer_delay_capacity") if k in raw}
    config = parse_sim_config(raw, **caps)
    spec = MarginSpec(name=parse_name(raw, name), vehicle_of=vehicle_of,
                      controllers=controllers, paths=paths, kinds=kinds,
                      budget_m=budget_cm / 100.0, compensators=compensators, lattices=lattices,
                      coarse_points=coarse, config=config, fixed_capacity=bool(caps), raw=raw)
    for vehicle in vehicle_of.values():
        vehicle_config(spec, vehicle)             # range beyond fixed buffers: refused now
    return spec


def margin_size(spec: MarginSpec) -> Size:
    """The rollouts a search flies at most: per vehicle and row, the coarse scan, the
    bisection inside one coarse interval and its confirming pass; one row per rollout batch."""
    rows = len(spec.controllers) * len(spec.paths) * len(spec.kinds)
    interval = max(math.ceil(spec.lattices[k][2] / (spec.coarse_points - 1)) for k in spec.kinds)
    per_row = spec.coarse_points + math.ceil(math.log2(max(interval, 2))) + interval
    return forward_size(len(spec.vehicle_of) * rows * per_row, rows, spec.config.dtype)


def load_margin(path: str) -> MarginSpec:
    return parse_margin(read_toml(path, "margin"), name=config_name(path),
                        config_dir=os.path.dirname(os.path.abspath(path)))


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
            "vehicle": None, "controller": r.controller, "path": spec.paths[r.path].label,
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


def run_margin(spec: MarginSpec, out_dir: str | None, progress: bool = True) -> dict:
    """Search every vehicle; write margin.json, margin.md and margin.png when out_dir."""
    if out_dir:
        writable_folder(out_dir)
    t0 = time.perf_counter()
    records = []
    bar = Progress(progress).bar(f"margin {spec.name}")
    for label, vehicle in spec.vehicle_of.items():
        for rec in search_vehicle(spec, vehicle, on_done=bar.update):
            records.append({**rec, "vehicle": label})
    bar.close()
    result = {"name": spec.name, "provenance": provenance(spec.raw, "margin"),
              "budget_cm": spec.budget_m * 100, "compensators": spec.compensators,
              "duration_s": spec.config.duration, "delay_read": spec.config.delay_read,
              "wall_s": time.perf_counter() - t0, "records": records}
    if out_dir:
        write_margin(result, out_dir)
    return result


def write_margin(result: dict, out_dir: str) -> None:
    """margin.json, margin.md and margin.png, replacing out_dir whole."""
    with replaced_folder(out_dir) as stage:
        atomic_write(os.path.join(stage, "margin.json"), json.dumps(result, indent=1))
        atomic_write(os.path.join(stage, "margin.md"), margin_table(result))
        plot_margins(result, os.path.join(stage, "margin.png"))


def _cell(rec) -> str:
    if rec["margin"] == "delay_scale":
        fmt = lambda v: f"×{v:.2f}"  # noqa: E731
    else:
        fmt = lambda v: f"{v * 1e3:.1f}"  # noqa: E731
    if rec["censored"] == "below_range":
        return f"over budget at {fmt(rec['range'][0])}"
    text = ("≥ " if rec["censored"] == "above_range" else "") + fmt(rec["value"])
    return text + (" †" if rec["recovers"] else "")


def margin_table(result: dict) -> str:
    """margin.md: one row per vehicle × path × controller."""
    lines = [f"# Delay margins: RMSE ≤ {result['budget_cm']:g} cm and no divergence "
             f"({result['duration_s']:g} s rollouts, compensators {result['compensators']}, "
             f"delay read {result['delay_read']})", "",
             "| Vehicle | Path | Controller | nominal RMSE (cm) | Δ_f margin (ms) | "
             "Δ_η margin (ms) | delay-scale margin |", "|---|---|---|---|---|---|---|"]
    groups = {}
    for r in result["records"]:
        groups.setdefault((r["vehicle"], r["path"], r["controller"]), {})[r["margin"]] = r
    for (v, p, c), by_kind in groups.items():
        any_rec = next(iter(by_kind.values()))
        cells = [_cell(by_kind[k]) if k in by_kind else "" for k in KINDS]
        lines.append(f"| {v} | {p} | {CONTROLLER_LABELS[c]} | "
                     f"{any_rec['nominal_rmse_m'] * 100:.2f} | " + " | ".join(cells) + " |")
    lines += ["", "A margin m is the largest lattice value (0.5 ms; ×0.05) whose rollout is "
              "within budget with every smaller coarse point also within budget; m + one step "
              "is not (the first crossing). † the error comes back within budget at a larger "
              "value (not monotone). ≥: no crossing inside the searched range; over budget at: "
              "out of budget already at the range's low end."]
    return "\n".join(lines) + "\n"


def plot_margins(result: dict, out_file: str) -> None:
    """Bars per controller for each margin kind, one panel per kind, nominal values marked."""
    plt = pyplot()

    recs = result["records"]
    kinds = [k for k in KINDS if any(r["margin"] == k for r in recs)]
    groups = list(dict.fromkeys((r["vehicle"], r["path"]) for r in recs))
    ctrls = list(dict.fromkeys(r["controller"] for r in recs))
    fig, axes = plt.subplots(1, len(kinds), figsize=(5.5 * len(kinds), 4.2), squeeze=False)
    width = 0.8 / max(len(groups), 1)
    for ax, kind in zip(axes[0], kinds):
        scale = 1.0 if kind == "delay_scale" else 1e3
        for g, (v, p) in enumerate(groups):
            vals, nominal = [], None
            for c in ctrls:
                r = next(r for r in recs if (r["vehicle"], r["path"], r["controller"],
                                             r["margin"]) == (v, p, c, kind))
                vals.append((r["value"] or 0.0) * scale)
                nominal = r["nominal_value"] * scale
            x = np.arange(len(ctrls)) + (g - (len(groups) - 1) / 2) * width
            bars = ax.bar(x, vals, width, label=f"{v} {p}")
            ax.hlines(nominal, x[0] - width / 2, x[-1] + width / 2,
                      colors=bars.patches[0].get_facecolor(), linestyles="--", lw=1)
        ax.set_xticks(np.arange(len(ctrls)), [CONTROLLER_LABELS[c] for c in ctrls], rotation=20)
        ax.set(title=f"{kind} margin (dashed: the vehicle's nominal value)",
               ylabel="×" if kind == "delay_scale" else "ms")
        ax.grid(axis="y", alpha=0.3)
    axes[0][0].legend(fontsize=7)
    fig.suptitle(f"delay margins, RMSE ≤ {result['budget_cm']:g} cm")
    fig.tight_layout()
    save_figure(fig, out_file, dpi=110)
    plt.close(fig)


def run_margin_file(path: str | None, overrides: dict, out_dir: str | None = None,
                    progress: bool = True, max_memory_gb: float = DEFAULT_MAX_MEMORY_GB) -> dict:
    """The `dcjax margin` command: a TOML config and/or flags (flags win)."""
    raw = read_toml(path, "margin") if path else {}
    raw.update(overrides)
    config_dir = os.path.dirname(os.path.abspath(path)) if path else "."
    spec = parse_margin(raw, name=config_name(path) if path else "margin", config_dir=config_dir)
    check_size(f"the margin search {spec.name!r}", margin_size(spec), max_memory_gb)
    out_dir = out_dir or os.path.join("results", spec.name)
    result = run_margin(spec, out_dir, progress=progress)
    print(margin_table(result))
    print(f"{len(result['records'])} margins in {result['wall_s']:.1f} s; wrote {out_dir}/")
    return result
