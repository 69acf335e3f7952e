"""`dcjax margin`: how much latency each controller tolerates on a vehicle.

For every vehicle × controller × path: the largest Δ_f alone, the largest Δ_η alone, and the
largest delay scale (Δ_f, Δ_η and 1/λ_η together) within an RMSE budget. The command's part:
the config parsed into a `dcjax.sim.margin_search.MarginSpec`, its size checked, the search
(`dcjax.sim.margin_search.search_vehicle`, whose docstring says how it finds them) run per
vehicle, and the outputs: margin.json, margin.md and margin.png.
"""

from __future__ import annotations

import json
import math
import os
import time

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
from dcjax.model.controllers import CONTROLLER_LABELS
from dcjax.sim.margin_search import (
    KINDS,
    RESOLUTION,
    UNITS,
    MarginSpec,
    search_vehicle,
    vehicle_config,
)

DEFAULT_RANGES = {"position_delay": (0.0, 0.2), "mixer_delay": (0.0, 0.05),
                  "delay_scale": (0.05, 8.0)}
TOP_KEYS = ({"name", "description", "vehicles", "controllers", "trajectories", "budget_cm",
             "compensators", "margins", "ranges", "coarse_points", "position_delay_capacity",
             "mixer_delay_capacity"} | set(SIM_KEYS))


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
        groups.setdefault((r["vehicle"], r["trajectory"], r["controller"]), {})[r["margin"]] = r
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
    groups = list(dict.fromkeys((r["vehicle"], r["trajectory"]) for r in recs))
    ctrls = list(dict.fromkeys(r["controller"] for r in recs))
    fig, axes = plt.subplots(1, len(kinds), figsize=(5.5 * len(kinds), 4.2), squeeze=False)
    width = 0.8 / max(len(groups), 1)
    for ax, kind in zip(axes[0], kinds):
        scale = 1.0 if kind == "delay_scale" else 1e3
        for g, (v, p) in enumerate(groups):
            vals, nominal = [], None
            for c in ctrls:
                r = next(r for r in recs if (r["vehicle"], r["trajectory"], r["controller"],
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
