"""Is the gradient tune optimal? Compare it with the best point of a dense lead-time grid.

    python benchmarks/tune_vs_grid.py [--config configs/tune_crazyflie.toml] [--points 9]

Runs `dcjax tune` on the config, then the sweep engine on a points³ grid over the same three
lead times (τ_f,xy, τ_f,z, τ_η, geometric spacing) with the same plant, controller, horizon
and training paths, and reports both mean training RMSEs. The sweep sets the leads through
Λ⁻¹ = τ - Δ with the plant's Δ, the tuner through Λ⁻¹ = τ with Δ = 0: by (5.14)/(5.17) these
fly identically, so the comparison also exercises the identifiability argument.
Writes results/tune_vs_grid.json.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import sys
import tempfile
import time


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    parser.add_argument("--config", default="configs/tune_crazyflie.toml")
    parser.add_argument("--points", type=int, default=9, help="grid points per lead time")
    parser.add_argument("--out", default="results/tune_vs_grid.json")
    args = parser.parse_args(argv)

    from dcjax.sim.runner import configure_jax

    configure_jax(None, cache=True)
    import numpy as np

    from dcjax.commands.sweep import parse_sweep, run_sweep
    from dcjax.commands.tune import load_tune, tune

    spec = load_tune(args.config)
    t0 = time.perf_counter()
    result = tune(spec, progress=True)
    tune_s = time.perf_counter() - t0
    raw = spec.raw
    plant = spec.plants[0]
    d_f, d_eta = float(plant.position_delay), float(plant.mixer_delay)
    lo_f, hi_f = d_f + 0.0005, 0.08
    lo_eta, hi_eta = max(d_eta + 0.0005, 0.005), 0.15
    lead_f = np.geomspace(lo_f, hi_f, args.points)
    lead_eta = np.geomspace(lo_eta, hi_eta, args.points)
    sweep_raw = {
        "name": "tune_vs_grid", "vehicles": [spec.vehicle], "controllers": [spec.controller],
        "trajectories": raw["train"]["trajectories"], "duration": spec.config.duration,
        "compensators": "known", "chunk_size": 2048,
        "grid": {"comp_lambda_f_xy": (1.0 / (lead_f - d_f)).tolist(),
                 "comp_lambda_f_z": (1.0 / (lead_f - d_f)).tolist(),
                 "comp_lambda_eta": (1.0 / (lead_eta - d_eta)).tolist(),
                 "size_scale": raw["train"].get("size_scale", [1.0]),
                 "speed_scale": raw["train"].get("speed_scale", [1.0])},
    }
    sweep = parse_sweep(sweep_raw)
    with tempfile.TemporaryDirectory() as out:
        t0 = time.perf_counter()
        run_sweep(sweep, out, progress=True)
        grid_s = time.perf_counter() - t0
        with open(os.path.join(out, "results.csv")) as f:
            rows = list(csv.DictReader(f))
    groups = {}
    for r in rows:
        key = (float(r["comp_lambda_f_xy"]), float(r["comp_lambda_f_z"]),
               float(r["comp_lambda_eta"]))
        groups.setdefault(key, []).append(float(r["rmse_m"]) if r["diverged"] == "false"
                                          else float("inf"))
    means = {k: float(np.mean(v)) for k, v in groups.items()}
    best_key = min(means, key=means.get)
    best = means[best_key]
    tuned = result["final_rmse_m"]["train"]
    report = {
        "config": args.config, "grid_points_per_lead": args.points,
        "grid_rollouts": len(rows), "grid_wall_s": grid_s, "tune_wall_s": tune_s,
        "tuned_train_rmse_m": tuned, "grid_best_train_rmse_m": best,
        "tuned_over_grid_best": tuned / best,
        "within_2_percent": tuned <= 1.02 * best,
        "tuned_lead_times": result["final_lead_times"],
        "grid_best_lead_times": {"lead_f_xy": 1 / best_key[0] + d_f,
                                 "lead_f_z": 1 / best_key[1] + d_f,
                                 "lead_eta": 1 / best_key[2] + d_eta},
        "nominal_train_rmse_m": result["initial_rmse_m"]["train"],
    }
    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(report, f, indent=1)
    print(json.dumps(report, indent=1))
    return 0 if report["within_2_percent"] else 1


if __name__ == "__main__":
    sys.exit(main())
