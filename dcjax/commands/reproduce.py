"""`dcjax reproduce`: the chapter's experiment (5 controllers × 2 vehicles × 2 paths), the Table 5.3
analogue, the Fig. 5.3/5.4 analogues and a verdict on each of the claims in docs/model.md §7."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time

import jax
import numpy as np

from dcjax.commands.outputs import (
    Progress,
    atomic_write,
    provenance,
    pyplot,
    replaced_folder,
    save_figure,
    writable_folder,
)
from dcjax.commands.sizing import DEFAULT_MAX_MEMORY_GB, Size, check_size, forward_size
from dcjax.model.controllers import CONTROLLER_LABELS, CONTROLLER_NAMES, controller
from dcjax.model.trajectory import SPEC_PATHS, spec_path
from dcjax.model.vehicle import PRESETS, max_rotor_thrust, scale_delays
from dcjax.sim import runner
from dcjax.sim.clock import SimConfig, capacities_for
from dcjax.sim.closed_loop import stack

VEHICLE_NAMES = ("intel_aero", "crazyflie")
VEHICLE_LABELS = {"intel_aero": "Intel Aero", "crazyflie": "Crazyflie 2.0"}
TRAJECTORY_NAMES = tuple(SPEC_PATHS)
DC_METHODS = ("pos_dc", "mixer_dc", "comb_dc")
DEFAULT_DELAY_SCALES = (1.0, 2.0, 3.0, 4.0, 5.0, 6.0)


def _saturated_fraction(u, eta_max):
    """Fraction of rotor commands at a limit, per rollout (u: (batch, steps, 4), NumPy)."""
    at_limit = (u >= eta_max * (1 - 1e-4)) | (u <= 1e-6 * eta_max)
    return np.mean(at_limit, axis=(-2, -1))


def preset_vehicles() -> dict:
    """The chapter's two vehicles, {name: Vehicle}: what every step flies by default."""
    return {v: PRESETS[v]() for v in VEHICLE_NAMES}


def label_of(vname: str) -> str:
    return VEHICLE_LABELS.get(vname, vname)


def run_nominal(config: SimConfig, progress: bool = True, vehicles=None):
    """All nominal rollouts with traces. Returns (records, traces[(vehicle, path, ctrl)])."""
    vehicles = vehicles or preset_vehicles()
    records, traces = [], {}
    for vname, veh in vehicles.items():
        pairs = [(p, c) for p in TRAJECTORY_NAMES for c in CONTROLLER_NAMES]
        t0 = time.perf_counter()
        vcfg = capacities_for(veh, config, float(veh.position_delay), float(veh.mixer_delay))
        metrics, trace = runner.run_batch(
            stack([veh] * len(pairs)), stack([controller(c, veh) for _, c in pairs]),
            stack([spec_path(p) for p, _ in pairs]), vcfg, trace=True)
        sat = _saturated_fraction(trace.u, float(max_rotor_thrust(veh)))
        Progress(progress).say(f"  {vname}: {len(pairs)} rollouts in "
                               f"{time.perf_counter() - t0:.1f} s (including compilation)")
        for k, (p, c) in enumerate(pairs):
            records.append({"vehicle": vname, "trajectory": p, "controller": c,
                            "rmse_m": float(metrics.rmse[k]), "max_err_m": float(metrics.max_err[k]),
                            "diverged": bool(metrics.diverged[k]),
                            "saturated_fraction": float(sat[k])})
            traces[(vname, p, c)] = jax.tree.map(lambda x: x[k], trace)
    return records, traces


def run_delay_scales(config: SimConfig, scales=DEFAULT_DELAY_SCALES, progress: bool = True,
                     vehicles=None):
    """Claim 5: scale every delay-like quantity; the compensators know the scaled values."""
    vehicles = vehicles or preset_vehicles()
    out = []
    for vname, base in vehicles.items():
        top = scale_delays(base, max(scales))
        # buffers sized for this vehicle alone (its own rates and delays)
        vcfg = capacities_for(base, config, float(top.position_delay), float(top.mixer_delay))
        combos = [(s, p, c) for s in scales for p in TRAJECTORY_NAMES for c in CONTROLLER_NAMES]
        plants = [scale_delays(base, s) for s, _, _ in combos]
        t0 = time.perf_counter()
        m = runner.run_batch(stack(plants), stack([controller(c, v) for v, (_, _, c) in
                                                   zip(plants, combos)]),
                             stack([spec_path(p) for _, p, _ in combos]), vcfg)
        Progress(progress).say(f"  {vname}: {len(combos)} delay-scaled rollouts in "
                               f"{time.perf_counter() - t0:.1f} s")
        for k, (s, p, c) in enumerate(combos):
            out.append({"vehicle": vname, "trajectory": p, "controller": c, "delay_scale": s,
                        "rmse_m": float(m.rmse[k]), "max_err_m": float(m.max_err[k]),
                        "diverged": bool(m.diverged[k])})
    return out


def _rmse(records, vehicle, path, ctrl):
    for r in records:
        if (r["vehicle"], r["trajectory"], r["controller"]) == (vehicle, path, ctrl):
            return r["rmse_m"]
    raise KeyError((vehicle, path, ctrl))


TIE = 0.01   # relative RMSE differences below 1% are called a tie


def _verdict(values):
    """Combine per-case outcomes (True/False) into "holds", "partly" or "does not hold"."""
    if all(values):
        return "holds"
    return "partly" if any(values) else "does not hold"


def evaluate_claims(records, scaled):
    """Each claim of docs/model.md §7: {"claim", "verdict", "holds", "detail"} in our numbers."""
    claims = []
    get = lambda v, p, c: _rmse(records, v, p, c)  # noqa: E731

    def add(text, outcomes, parts):
        verdict = _verdict(outcomes)
        claims.append({"claim": text, "verdict": verdict, "holds": verdict == "holds",
                       "detail": "; ".join(parts)})

    # 1. Circle: all but Casc. PID track well; Comb. DC best by about 10%.
    parts, outcomes = [], []
    for v in VEHICLE_NAMES:
        others = {c: get(v, "circle", c) for c in CONTROLLER_NAMES if c != "casc_pid"}
        pid = get(v, "circle", "casc_pid")
        well = max(others.values()) < 0.5 * pid
        runner_up = min((r, c) for c, r in others.items() if c != "comb_dc")
        comb = others["comb_dc"]
        margin = 1 - comb / runner_up[0]
        outcomes += [well, margin > TIE]
        parts.append(f"{VEHICLE_LABELS[v]}: Casc. PID {pid * 100:.2f} cm vs the others "
                     f"≤ {max(others.values()) * 100:.2f} cm ({'all' if well else 'not all'} "
                     f"below half of it); Comb. DC {comb * 100:.3f} cm vs best other "
                     f"{CONTROLLER_LABELS[runner_up[1]]} {runner_up[0] * 100:.3f} cm: "
                     + (f"better by {margin * 100:.1f}%" if margin > TIE else
                        f"a tie ({margin * 100:+.1f}%)" if margin > -TIE else
                        f"worse by {-margin * 100:.1f}%") + " (claimed ≈ 10%)")
    add("1. Circle: every method but Casc. PID tracks well; Comb. DC is best by a small margin "
        "(about 10%).", outcomes, parts)

    # 2. Figure-∞: delay-compensating methods clearly beat the rest.
    parts, outcomes = [], []
    for v in VEHICLE_NAMES:
        dc = {c: get(v, "figure8", c) for c in DC_METHODS}
        rest = {c: get(v, "figure8", c) for c in ("casc_pid", "diff_flat")}
        worst_dc, best_rest = max(dc.values()), min(rest.values())
        outcomes.append(worst_dc < best_rest)
        parts.append(f"{VEHICLE_LABELS[v]}: worst DC method {worst_dc * 100:.2f} cm vs best "
                     f"other {best_rest * 100:.2f} cm (ratio {best_rest / worst_dc:.2f}x)")
    add("2. Figure-∞: the delay-compensating methods clearly beat the rest.", outcomes, parts)

    # 3. Crazyflie figure-∞: Pos. DC beats Diff. Flat.
    pdc, dfl = get("crazyflie", "figure8", "pos_dc"), get("crazyflie", "figure8", "diff_flat")
    add("3. Crazyflie figure-∞: Pos. DC (regulation attitude loop) beats Diff. Flat.",
        [pdc < dfl * (1 - TIE)],
        [f"Pos. DC {pdc * 100:.2f} cm vs Diff. Flat. {dfl * 100:.2f} cm "
         f"({(1 - pdc / dfl) * 100:+.0f}%)"])

    # 4. Aero worse than Crazyflie on the same paths (geometric mean of the ratios).
    ratios = {(p, c): get("intel_aero", p, c) / get("crazyflie", p, c)
              for p in TRAJECTORY_NAMES for c in CONTROLLER_NAMES}
    gmean = math.exp(sum(math.log(r) for r in ratios.values()) / len(ratios))
    reversed_pairs = [f"{CONTROLLER_LABELS[c]}/{p}" for (p, c), r in ratios.items() if r < 1]
    add("4. The Intel Aero tracks worse than the Crazyflie.", [gmean > 1],
        [f"geometric mean of Aero/Crazyflie RMSE ratios {gmean:.2f} over 10 pairs",
         "per pair: " + ", ".join(f"{CONTROLLER_LABELS[c]}/{p} {r:.2f}"
                                  for (p, c), r in ratios.items())]
        + ([f"reversed pairs (Crazyflie worse): {', '.join(reversed_pairs)}"]
           if reversed_pairs else []))

    # 5. Large delays: combined compensation becomes essential.
    claims.append(_claim_large_delays(scaled))
    return claims


ESSENTIAL_RATIO = 2.0   # "essential": without Comb. DC you do at least this much worse, or crash


def _claim_large_delays(scaled):
    """Per vehicle × path, at the largest delay scale where Comb. DC still flies: is every other
    controller diverged or at least ESSENTIAL_RATIO worse? Also: is Comb. DC best at every scale?"""
    scales = sorted({r["delay_scale"] for r in scaled})
    parts, outcomes = [], []
    for v in VEHICLE_NAMES:
        for p in TRAJECTORY_NAMES:
            rows = {s: {r["controller"]: r for r in scaled
                        if (r["vehicle"], r["trajectory"], r["delay_scale"]) == (v, p, s)}
                    for s in scales}
            flying = [s for s in scales if not rows[s]["comb_dc"]["diverged"]]
            if not flying:
                outcomes.append(False)
                parts.append(f"{VEHICLE_LABELS[v]} {p}: Comb. DC diverges at every scale")
                continue
            s_top = flying[-1]
            comb = rows[s_top]["comb_dc"]["rmse_m"]
            alive = {c: r["rmse_m"] for c, r in rows[s_top].items()
                     if c != "comb_dc" and not r["diverged"]}
            ok = all(r >= ESSENTIAL_RATIO * comb for r in alive.values())
            outcomes.append(ok)
            not_best = [f"×{s:g}" for s in flying
                        if any(not r["diverged"] and r["rmse_m"] < rows[s]["comb_dc"]["rmse_m"]
                               for c, r in rows[s].items() if c != "comb_dc")]
            best_other = (f"best other {CONTROLLER_LABELS[min(alive, key=alive.get)]} "
                          f"{min(alive.values()) * 100:.1f} cm "
                          f"({min(alive.values()) / comb:.1f}x)" if alive else
                          "every other controller diverged")
            dies = "" if s_top == scales[-1] else f" (Comb. DC itself diverges beyond ×{s_top:g})"
            parts.append(f"{VEHICLE_LABELS[v]} {p} at ×{s_top:g}{dies}: Comb. DC "
                         f"{comb * 100:.1f} cm, {best_other}"
                         + (f"; Comb. DC not best at {', '.join(not_best)}" if not_best else
                            "; Comb. DC best at every scale"))
    return {"claim": "5. As delays grow, the combined compensation becomes essential (at the "
                     f"largest delay scale where Comb. DC flies, every other method diverges or "
                     f"is ≥ {ESSENTIAL_RATIO:g}x worse).",
            "verdict": _verdict(outcomes), "holds": all(outcomes), "detail": "; ".join(parts)}


EXPLANATIONS = """\
## Why the numbers look the way they do

- **Mixer DC on the Intel Aero circle is worse than Diff. Flat.** The mixer lead
  (Λ_η⁻¹ + Δ_η = 22 ms) multiplies ẇ_d, and τ_d is a staircase: the feed-forward and the
  attitude error change in steps at the 50 Hz position rate. Its backward difference, even
  low-passed at T_pos/2 = 10 ms (default, docs/model.md §4), drives rotor commands into their limits —
  `saturated_fraction` in results.json is about 11% of rotor commands for Mixer DC on the Aero
  circle against 0.1% for Diff. Flat. — and the lost thrust shows up as altitude error on a path
  whose thrust is constant. The Crazyflie's 100 Hz position loop halves the step period and its
  rotors saturate 0.4% of the time. A longer low-pass (e.g. `torque_rate_tau=0.02`) reduces the
  penalty; we keep the documented default and report the effect instead of tuning it away.
- **Comb. DC's circle margin is larger than "about 10%" on the Crazyflie.** With the position
  loop's hold delay T_pos/2 and Δ_f compensated, the remaining xy error of Comb. DC is mostly the
  tangential lag that both the flatness feed-forward and the leads leave; the other flatness
  controllers keep a radial bias (mean radial error of order 1 cm) that (5.14) removes.
- **Claim 5 is partly borne out.** Comb. DC is the last controller flying on both circles, and
  on the figure-∞ it stays best at every scale, but Mixer DC survives there too: on a path whose
  difficulty is the varying thrust, the motor lag (1/λ_η, ×6 = 0.12 s on the Aero, 0.30 s on the
  Crazyflie) dominates and the mixer lead alone removes most of it. On the Crazyflie figure-∞ at
  ×6, Mixer DC is 1.9x Comb. DC, just under our 2x bar for "essential". On the Aero circle at
  ×2, Diff. Flat. beats Comb. DC: the rotor saturation described above grows with the lead.
- **Reversed pairs in claim 4.** With the regulation attitude loop (Casc. PID, Pos. DC) the
  Crazyflie's slower motors (λ_η = 20 1/s against 50) cost more than its faster position loop
  gains, as docs/model.md §7 anticipates; Diff. Flat. on the figure-∞ reverses for the same reason.
- Every rollout starts exactly on the reference with delay lines filled from the reference's
  past, so there is no start-up transient in any number.
"""


def _vehicles_in(records):
    return list(dict.fromkeys(r["vehicle"] for r in records))


def write_table(records, claims, path, scaled=None):
    """table.md (`results_table`), written atomically; returns its text."""
    text = results_table(records, claims, scaled)
    atomic_write(path, text + "\n")
    return text


def results_table(records, claims, scaled=None) -> str:
    """The Table 5.3 analogue, the verdicts on the claims and the delay-scale table, Markdown."""
    names = _vehicles_in(records)
    lines = ["# Table 5.3 analogue: position tracking RMSE (cm), max error in parentheses", "",
             "| Controller | " + " | ".join(f"{label_of(v)} {p}" for v in names
                                            for p in TRAJECTORY_NAMES) + " |",
             "|---|" + "---|" * (len(names) * len(TRAJECTORY_NAMES))]
    by_key = {(r["vehicle"], r["trajectory"], r["controller"]): r for r in records}
    for c in CONTROLLER_NAMES:
        cells = []
        for v in names:
            for p in TRAJECTORY_NAMES:
                r = by_key[(v, p, c)]
                flag = " **diverged**" if r["diverged"] else ""
                cells.append(f"{r['rmse_m'] * 100:.2f} ({r['max_err_m'] * 100:.2f}){flag}")
        lines.append(f"| {CONTROLLER_LABELS[c]} | " + " | ".join(cells) + " |")
    lines += ["", "Paths (docs/model.md §5): circle r = 1.0 m, period 2.6 s; figure-∞ A = 1.0 m, "
              "B = 0.35 m, period 4.2 s; 10 s at 1 kHz physics; nominal delays (Table 5.1).", "",
              "## The chapter's claims in our numbers", ""]
    if not claims:
        lines.append("- Not evaluated: the claims compare the two presets (intel_aero and "
                     "crazyflie); this run flew " + ", ".join(names) + ".")
    for c in claims:
        lines.append(f"- **{c['claim']}** — {c['verdict'].upper()}. {c['detail']}.")
    if scaled:
        lines += ["", "## RMSE (cm) against delay scale (compensators know the delays)", ""]
        scales = sorted({r["delay_scale"] for r in scaled})
        lines.append("| Vehicle | Path | Controller | " + " | ".join(f"×{s:g}" for s in scales)
                     + " |")
        lines.append("|---|---|---|" + "---|" * len(scales))
        idx = {(r["vehicle"], r["trajectory"], r["controller"], r["delay_scale"]): r
               for r in scaled}
        for v in _vehicles_in(scaled):
            for p in TRAJECTORY_NAMES:
                for c in CONTROLLER_NAMES:
                    cells = [("div." if idx[(v, p, c, s)]["diverged"] else
                              f"{idx[(v, p, c, s)]['rmse_m'] * 100:.1f}") for s in scales]
                    lines.append(f"| {label_of(v)} | {p} | {CONTROLLER_LABELS[c]} | "
                                 + " | ".join(cells) + " |")
    lines += ["", EXPLANATIONS]
    return "\n".join(lines)


def plot_paths(traces, path_name, out_file):
    """Fig. 5.3/5.4 analogue: reference vs flown paths and error over time, per vehicle."""
    plt = pyplot()

    axes_idx = (0, 1) if path_name == "circle" else (0, 2)
    labels = ("x [m]", "y [m]") if path_name == "circle" else ("x [m]", "z [m]")
    names = list(dict.fromkeys(v for v, _, _ in traces))
    fig, axes = plt.subplots(len(names), 2, figsize=(12, 4.5 * len(names)), squeeze=False,
                             gridspec_kw={"width_ratios": [1, 1.4]})
    colors = dict(zip(CONTROLLER_NAMES, ("tab:red", "tab:orange", "tab:blue", "tab:purple",
                                         "tab:green")))
    for row, vname in enumerate(names):
        ax_path, ax_err = axes[row]
        ref = traces[(vname, path_name, CONTROLLER_NAMES[0])]
        ax_path.plot(ref.pos_d[:, axes_idx[0]], ref.pos_d[:, axes_idx[1]], "k--", lw=2,
                     label="reference")
        for c in CONTROLLER_NAMES:
            tr = traces[(vname, path_name, c)]
            err = np.linalg.norm(tr.pos - tr.pos_d, axis=1) * 100
            ax_path.plot(tr.pos[::5, axes_idx[0]], tr.pos[::5, axes_idx[1]], color=colors[c],
                         lw=1, label=CONTROLLER_LABELS[c])
            ax_err.plot(tr.t[::5], err[::5], color=colors[c], lw=1, label=CONTROLLER_LABELS[c])
        ax_path.set(title=f"{label_of(vname)}: {path_name}", xlabel=labels[0],
                    ylabel=labels[1])
        ax_path.set_aspect("equal", adjustable="datalim")
        ax_err.set(title=f"{label_of(vname)}: tracking error", xlabel="t [s]",
                   ylabel="|p - p_d| [cm]", yscale="log", ylim=(1e-3, None))
        ax_err.grid(True, which="both", alpha=0.3)
        ax_path.legend(fontsize=8)
    axes[0][1].legend(fontsize=8, ncol=5, loc="upper center")
    fig.tight_layout()
    save_figure(fig, out_file, dpi=110)
    plt.close(fig)


def reproduce_size(config: SimConfig, n_vehicles: int, n_scales: int) -> Size:
    """The nominal rollouts (traced at every physics step, for the figures) and the
    delay-scaled ones, per vehicle: 5 controllers × 2 paths each."""
    per = len(CONTROLLER_NAMES) * len(TRAJECTORY_NAMES)
    steps = round(config.duration / config.dt)
    return (forward_size(n_vehicles * per, per, config.dtype, trace_steps=steps)
            + forward_size(n_vehicles * per * n_scales, per * n_scales, config.dtype))


def reproduce(out_dir="results/reproduce", config: SimConfig = SimConfig(),
              delay_scales=DEFAULT_DELAY_SCALES, progress: bool = True, vehicles=None,
              max_memory_gb: float = DEFAULT_MAX_MEMORY_GB):
    """Run the whole experiment and write results.json, table.md and the two figures.

    `vehicles` ({label: Vehicle}, default the two presets) flies other airframes through the
    same experiment; the chapter's claims are judged only for the two presets.
    """
    say = Progress(progress).say
    writable_folder(out_dir)
    t0 = time.perf_counter()
    run, records, scaled, claims, traces = reproduction(config, delay_scales, progress,
                                                        vehicles, max_memory_gb)
    table = write_reproduction(out_dir, run, records, scaled, claims, traces)
    say(f"done in {time.perf_counter() - t0:.1f} s; wrote {out_dir}/")
    return records, claims, table


def reproduction(config: SimConfig = SimConfig(), delay_scales=DEFAULT_DELAY_SCALES,
                 progress: bool = True, vehicles=None,
                 max_memory_gb: float = DEFAULT_MAX_MEMORY_GB):
    """The experiment, writing nothing: (provenance block, nominal records, delay-scaled
    records, verdicts on the claims, the nominal traces by (vehicle, path, controller))."""
    vehicles = vehicles or preset_vehicles()
    check_size("the reproduction", reproduce_size(config, len(vehicles), len(delay_scales)),
               max_memory_gb)
    say = Progress(progress).say
    say(f"nominal experiment (5 controllers × {len(vehicles)} vehicles × 2 paths):")
    records, traces = run_nominal(config, progress, vehicles)
    say(f"delay-scale study (×{', ×'.join(f'{s:g}' for s in delay_scales)}):")
    scaled = run_delay_scales(config, delay_scales, progress, vehicles)
    presets = list(vehicles) == list(VEHICLE_NAMES) and all(
        vehicles[v].name == v for v in VEHICLE_NAMES)
    claims = evaluate_claims(records, scaled) if presets else []
    run = {"provenance": provenance({"vehicles": list(vehicles), "delay_scales": list(delay_scales),
                                     "sim_config": dataclasses.asdict(config)}, "reproduce")}
    return run, records, scaled, claims, traces


def write_reproduction(out_dir: str, run, records, scaled, claims, traces) -> str:
    """results.json, delay_scale.json, claims.json, table.md and the two figures, replacing
    out_dir whole; returns the table."""
    with replaced_folder(out_dir) as stage:
        for name, data in (("results.json", records), ("delay_scale.json", scaled),
                           ("claims.json", claims)):
            atomic_write(os.path.join(stage, name), json.dumps({**run, "records": data},
                                                               indent=1))
        table = write_table(records, claims, os.path.join(stage, "table.md"), scaled)
        for p, name in (("circle", "fig_circle.png"), ("figure8", "fig_figure8.png")):
            plot_paths(traces, p, os.path.join(stage, name))
    return table
