"""`dcjax bench`: rollout throughput, compile time and memory, forward and gradient, against
baselines of the same closed loop: a compiled numba program (`dcjax.sim.baseline_numba`, when
numba is installed), NumPy vectorised over the batch, and a per-rollout Python loop.

rollout-steps/s = rollouts × physics steps / wall seconds, for 10 s rollouts at 1 kHz on the
Crazyflie (its 500 Hz attitude loop makes it the heavier of the two presets) flying the
figure-∞. Compile time is measured apart (lower + compile); runs block on the results; rates
are the median and the min over repeats after a warm-up. Batches are sharded over every local
device (one per core with the CLI's default). Peak memory is XLA's own account of the compiled
program (arguments + outputs + temporaries, `memory_analysis`).
"""

from __future__ import annotations

import json
import os
import statistics
import time
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from dcjax.commands.outputs import (
    Progress,
    atomic_write,
    provenance,
    pyplot,
    save_figure,
    writable_file,
)
from dcjax.errors import DcjaxError
from dcjax.model.controllers import CONTROLLER_NAMES, controller
from dcjax.model.trajectory import SPEC_PATHS, figure_eight, spec_path
from dcjax.model.vehicle import crazyflie
from dcjax.sim import runner
from dcjax.sim.clock import SimConfig, has_flapping_moment, loop_structure
from dcjax.sim.closed_loop import rollout, stack

FULL_BATCHES = (1, 16, 256, 1024, 4096, 16384)
DURATION = 10.0


def _devices(batch):
    """Every local device when the batch splits evenly over them, else one (timings of a
    padded batch would count the padding)."""
    devices = jax.local_devices()
    return tuple(devices if batch % len(devices) == 0 else devices[:1])


def bench_inputs(batch, dtype, name="casc_pid", vehicle=None):
    """`batch` copies of one rollout's (vehicle, controller, figure-∞) as device arrays
    (broadcast: stacking thousands of small arrays one by one costs seconds of Python)."""
    veh = jax.tree.map(lambda x: jnp.asarray(x, dtype), vehicle or crazyflie())
    one = (veh, controller(name, veh, dtype=dtype), figure_eight(dtype=dtype))
    return jax.tree.map(jnp.asarray, runner.broadcast_rows(one, batch))


def _time(fn, args, repeats, warmup=True):
    if warmup:
        jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return times


def _peak_mb(compiled):
    try:
        m = compiled.memory_analysis()
        total = (m.argument_size_in_bytes + m.output_size_in_bytes + m.temp_size_in_bytes)
        return total / 2**20
    except Exception:  # noqa: BLE001 - not every backend reports it
        return None


def _record(ctrl, batch, dtype, mode, steps, times, compile_s, peak, devices):
    rates = [batch * steps / t for t in times]
    return {"controller": ctrl, "batch": batch, "dtype": dtype, "mode": mode,
            "rollout_steps_per_s": statistics.median(rates),
            "rollout_steps_per_s_min": min(rates), "compile_s": compile_s,
            "peak_mem_mb": peak, "devices": devices, "repeats": len(times)}


def bench_forward(batch, dtype, config, repeats, warmup, progress: bool = True, vehicle=None):
    """One compiled program per (batch, dtype); every controller reuses it (same structure)."""
    devices = _devices(batch)
    n_dev = len(devices)
    fn, sharding = runner.rollout_program(config, False, devices)
    args = jax.device_put(bench_inputs(batch, dtype, vehicle=vehicle), sharding)
    t0 = time.perf_counter()
    compiled = fn.lower(*args).compile()
    compile_s = time.perf_counter() - t0
    peak = _peak_mb(compiled)
    steps = loop_structure(vehicle or crazyflie(), config).n_steps
    out = []
    for k, name in enumerate(CONTROLLER_NAMES):
        args = jax.device_put(bench_inputs(batch, dtype, name, vehicle), sharding)
        times = _time(compiled, args, repeats, warmup=warmup and k == 0)
        out.append(_record(name, batch, config.dtype, "forward", steps, times, compile_s, peak,
                           n_dev))
        Progress(progress).say(f"  forward {config.dtype} batch {batch:>5} {name:9s} "
                 f"{out[-1]['rollout_steps_per_s']:.3g} rollout-steps/s")
    return out


def _comp_loss(config):
    def loss(params, vehicles, ctrl, trajs):
        import dataclasses

        c = dataclasses.replace(ctrl, comp_lambda_f=ctrl.comp_lambda_f * params[0],
                                comp_delta_f=ctrl.comp_delta_f * params[1],
                                comp_lambda_eta=ctrl.comp_lambda_eta * params[2],
                                comp_delta_eta=ctrl.comp_delta_eta * params[3])
        m = jax.vmap(lambda v, t: rollout(v, c, t, config))(vehicles, trajs)
        return jnp.mean(m.rmse)

    return loss


def bench_gradient(batch, mode, config, repeats, progress: bool = True, vehicle=None):
    """d(mean RMSE)/d(Λ_f, Δ_f, Λ_η, Δ_η scales) for Comb. DC, forward or reverse mode."""
    import dataclasses

    cfg = dataclasses.replace(config, checkpoint=(mode == "grad_rev"))
    loss = _comp_loss(cfg)
    if mode == "grad_fwd":
        def grad(p, v, c, t):
            basis = jnp.eye(4, dtype=p.dtype)
            return jax.vmap(lambda e: jax.jvp(lambda q: loss(q, v, c, t), (p,), (e,))[1])(basis)
    else:
        grad = jax.grad(loss)
    vehicles, ctrls, trajs = bench_inputs(batch, cfg.jnp_dtype, "comb_dc", vehicle)
    ctrl = jax.tree.map(lambda x: x[0], ctrls)
    params = jnp.ones(4, cfg.jnp_dtype)
    devices = _devices(batch)                     # rollouts sharded, parameters replicated
    n_dev = len(devices)
    fn = runner.sharded_jit(grad, (False, True, False, True), devices)
    args = (params, vehicles, ctrl, trajs)
    t0 = time.perf_counter()
    compiled = fn.lower(*args).compile()
    compile_s = time.perf_counter() - t0
    steps = loop_structure(vehicle or crazyflie(), cfg).n_steps
    times = _time(compiled, args, repeats)
    rec = _record("comb_dc", batch, cfg.dtype, mode, steps, times, compile_s,
                  _peak_mb(compiled), n_dev)
    Progress(progress).say(f"  {mode} {cfg.dtype} batch {batch:>5} comb_dc "
             f"{rec['rollout_steps_per_s']:.3g} rollout-steps/s, peak {rec['peak_mem_mb']:.0f} MB")
    return rec


def bench_compile_all(config, vehicle=None):
    """Compile time of one forward program that flies all five controllers side by side."""
    veh = vehicle or crazyflie()
    args = (stack([veh] * 5), stack([controller(c, veh) for c in CONTROLLER_NAMES]),
            stack([figure_eight()] * 5))
    fn, _ = runner.rollout_program(config, False, _devices(5))
    t0 = time.perf_counter()
    fn.lower(*args).compile()
    return time.perf_counter() - t0


def _baseline_record(implementation, controller_name, batch, dtype, rate, **extra):
    return {"implementation": implementation, "controller": controller_name, "batch": batch,
            "dtype": dtype, "rollout_steps_per_s": rate, **extra}


def load_numba_baseline():
    """`dcjax.sim.baseline_numba`, or (None, why) when numba is not installed."""
    import importlib.util

    if importlib.util.find_spec("numba") is None:
        return None, "numba is not installed (pip install -e '.[bench]')"
    from dcjax.sim import baseline_numba

    return baseline_numba, None


def bench_numba(config, controllers, batch, dtypes, repeats, progress: bool = True,
                vehicle=None):
    """The compiled numba program of the same closed loop, at dcjax's own batch and horizon
    (compilation excluded, as for dcjax). Returns (records, skipped reason or None)."""
    module, why = load_numba_baseline()
    if module is None:
        Progress(progress).say(f"  baseline numba skipped: {why}")
        return [], why
    import dataclasses

    out = []
    for dtype in dtypes:
        cfg = dataclasses.replace(config, dtype=dtype)
        # numba compiles at the first call: time one short rollout
        one = jax.tree.map(np.asarray, bench_inputs(1, jnp.dtype(dtype), "comb_dc", vehicle))
        short = module.pack(*one, dataclasses.replace(cfg, duration=loop_structure(
            vehicle or crazyflie(), cfg).dt_position))
        t0 = time.perf_counter()
        module.run(short, dtype)
        compile_s = time.perf_counter() - t0
        for name in controllers:
            args = jax.tree.map(np.asarray, bench_inputs(batch, jnp.dtype(dtype), name, vehicle))
            rate = module.rate(module.pack(*args, cfg), dtype, repeats)
            out.append(_baseline_record("numba", name, batch, dtype, rate,
                                        horizon_s=cfg.duration, compile_s=compile_s,
                                        repeats=repeats))
            Progress(progress).say(f"  baseline numba       {dtype} batch {batch:>5} {name:9s} "
                     f"{rate:.3g} rollout-steps/s")
    return out, None


def bench_baselines(config, progress: bool = True, vehicle=None):
    """NumPy (vectorised over the batch) and a per-rollout Python loop, Casc. PID, float64,
    over 1 s (they are 10³–10⁴ times slower, so the rate is steady well before that)."""
    import dataclasses

    from dcjax.sim.baseline_numpy import initial_state, run_numpy_batch, run_python_loop

    cfg = dataclasses.replace(config, duration=1.0, dtype="float64")
    steps = loop_structure(vehicle or crazyflie(), cfg).n_steps
    out = []
    for label, fn, batch in (("numpy", run_numpy_batch, 256),
                             ("python_loop", run_python_loop, 2)):
        args = bench_inputs(batch, jnp.float64, vehicle=vehicle)
        state = initial_state(*args, cfg)
        t0 = time.perf_counter()
        fn(*args, cfg, state=state)
        wall = time.perf_counter() - t0
        out.append(_baseline_record(label, "casc_pid", batch, "float64", batch * steps / wall,
                                    horizon_s=cfg.duration))
        Progress(progress).say(f"  baseline {label:11s}  float64 batch {batch:>5} casc_pid  "
                 f"{out[-1]['rollout_steps_per_s']:.3g} rollout-steps/s")
    return out


STEP_SIZES = (1e-3, 2e-3)


def bench_step_sizes(batch, progress: bool = True, vehicle=None, repeats=2):
    """Rates users read, per physics step size (RK4): 10-s flights per second and simulated
    seconds per second for Comb. DC at `batch`, beside rollout-steps/s; and how far each step
    size moves the RMSE of the standard experiments (5 controllers × both presets × both paths,
    10 s) from 1 ms RK4, in µm (max over the 20)."""
    from dcjax.model.vehicle import PRESETS

    standard = []
    for vname in ("intel_aero", "crazyflie"):
        veh = PRESETS[vname]()
        items = [(veh, controller(c, veh), spec_path(p)) for p in SPEC_PATHS
                 for c in CONTROLLER_NAMES]
        standard.append([stack(list(col)) for col in zip(*items)])
    rmse = {}
    out = []
    for dt in STEP_SIZES:
        cfg = SimConfig(duration=DURATION, dt=dt)
        rmse[dt] = np.concatenate([runner.run_batch(*args, cfg).rmse for args in standard])
        devices = _devices(batch)
        fn, sharding = runner.rollout_program(cfg, False, devices)
        args = jax.device_put(bench_inputs(batch, jnp.float32, "comb_dc", vehicle), sharding)
        compiled = fn.lower(*args).compile()
        times = _time(compiled, args, repeats)
        wall = statistics.median(times)
        steps = loop_structure(vehicle or crazyflie(), cfg).n_steps
        diff = np.abs(rmse[dt] - rmse[STEP_SIZES[0]])
        out.append({"integrator": "rk4", "dt_s": dt, "controller": "comb_dc", "batch": batch,
                    "rollout_steps_per_s": batch * steps / wall,
                    "flights_10s_per_s": batch / wall * (DURATION / 10.0),
                    "simulated_s_per_s": batch * DURATION / wall,
                    "max_rmse_change_um_vs_1ms": float(np.max(diff) * 1e6),
                    "repeats": len(times)})
        Progress(progress).say(f"  rk4 dt {dt * 1e3:g} ms: "
                               f"{out[-1]['flights_10s_per_s']:.0f} flights/s, "
                               f"{out[-1]['simulated_s_per_s']:.3g} simulated s/s, max RMSE "
                               f"change {out[-1]['max_rmse_change_um_vs_1ms']:.2f} µm")
    return out


def plot_rates(records, out_file):
    plt = pyplot()

    fig, ax = plt.subplots(figsize=(7, 4.5))
    for dtype, ls in (("float32", "-"), ("float64", "--")):
        for name in CONTROLLER_NAMES:
            pts = sorted((r["batch"], r["rollout_steps_per_s"]) for r in records
                         if r["mode"] == "forward" and r["dtype"] == dtype
                         and r["controller"] == name)
            if pts:
                ax.plot(*zip(*pts), ls, marker="o", ms=3, label=f"{name} {dtype}")
    ax.set(xscale="log", yscale="log", xlabel="batch (rollouts)", ylabel="rollout-steps/s",
           title="dcjax forward throughput (10 s at 1 kHz)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    save_figure(fig, out_file, dpi=110)
    plt.close(fig)


def speedup_over_baselines(records, baselines) -> dict:
    """dcjax's forward rate over each baseline's, same controller and dtype, dcjax at its best
    batch ("dcjax_over_<implementation>_<controller>_<dtype>"; None where dcjax has no such run)."""
    out = {}
    for b in baselines:
        best = max((r["rollout_steps_per_s"] for r in records if r["mode"] == "forward"
                    and r["controller"] == b["controller"] and r["dtype"] == b["dtype"]),
                   default=None)
        key = f"dcjax_over_{b['implementation']}_{b['controller']}_{b['dtype']}"
        out[key] = best / b["rollout_steps_per_s"] if best else None
    return out


def gradient_over_forward(records) -> dict:
    """Each forward-mode gradient's rate over the forward rate of the same controller, batch and
    dtype in the same run ("grad_fwd_<controller>_<dtype>_batch<batch>"; the target of
    docs/benchmarks.md is >= 1/8 for Comb. DC at 4096). Rates count rollout-steps of the primal flight in both."""
    forward = {(r["controller"], r["dtype"], r["batch"]): r["rollout_steps_per_s"]
               for r in records if r["mode"] == "forward"}
    out = {}
    for r in records:
        key = (r["controller"], r["dtype"], r["batch"])
        if r["mode"] == "grad_fwd" and key in forward:
            out[f"grad_fwd_{key[0]}_{key[1]}_batch{key[2]}"] = (r["rollout_steps_per_s"]
                                                             / forward[key])
    return out


def run_bench(quick: bool = False, out_file: str = "results/bench.json", progress: bool = True,
              vehicle=None, vehicle_label: str = "crazyflie") -> dict:
    """The whole suite (quick: forward float32 at batch 4096 for every controller, a warmed call
    timed twice, compile time and the baselines, in 1-2 minutes on 2 cores), flown by
    `vehicle` (default the Crazyflie preset)."""
    if vehicle is not None and has_flapping_moment(vehicle):
        raise DcjaxError(f"dcjax bench times the chapter's plant, against baselines that do not "
                         f"model a flapping moment; {vehicle_label} has flapping_moment = "
                         f"{float(np.asarray(vehicle.flapping_moment)):g} N m per m/s: bench a "
                         f"copy with flapping_moment = 0")
    writable_file(out_file, "bench output")
    missing = runner.missing_compiler_options(runner.devices_of())
    if missing:
        warnings.warn(f"this jaxlib's CPU compiler lacks {', '.join(missing)}: the programs "
                      f"compile with XLA's defaults, and the rates below are theirs "
                      f"(docs/benchmarks.md measured them with the options)", stacklevel=2)
    config = SimConfig(duration=DURATION)
    t_start = time.perf_counter()
    records = []
    batches = (4096,) if quick else FULL_BATCHES
    dtypes = [("float32", jnp.float32)]
    if not quick and jax.config.jax_enable_x64:
        dtypes.append(("float64", jnp.float64))
    for label, dt in dtypes:
        cfg = SimConfig(duration=DURATION, dtype=label)
        for b in batches:
            repeats = 2 if quick or b > 1024 else 3
            records += bench_forward(b, dt, cfg, repeats, warmup=True, progress=progress,
                                     vehicle=vehicle)
    if not quick:
        for mode, batch in (("grad_fwd", 256), ("grad_fwd", 4096), ("grad_rev", 256),
                            ("grad_rev", 1024)):
            records.append(bench_gradient(batch, mode, config, repeats=1, progress=progress,
                                          vehicle=vehicle))
    ratios = gradient_over_forward(records)
    for key, ratio in ratios.items():
        Progress(progress).say(f"  {key}: 1/{1 / ratio:.1f} of the forward rate")
    if quick:   # the batch-4096 program already flies all five (they differ only in leaves)
        compile_all = next(r["compile_s"] for r in records if r["mode"] == "forward")
    else:
        compile_all = bench_compile_all(config, vehicle)
    Progress(progress).say("  compile, all five controllers in one forward program: "
                           f"{compile_all:.2f} s")
    step_sizes = [] if quick else bench_step_sizes(4096, progress, vehicle)
    numba_dtypes = [label for label, _ in dtypes]
    numba_controllers = ("comb_dc",) if quick else CONTROLLER_NAMES
    numba_records, numba_skipped = bench_numba(config, numba_controllers, 4096, numba_dtypes,
                                               1 if quick else 3, progress, vehicle)
    baselines = numba_records + bench_baselines(config, progress, vehicle)
    speedups = speedup_over_baselines(records, baselines)
    result = {
        "provenance": provenance({"quick": quick, "vehicle": vehicle_label}, "bench"),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "vehicle": vehicle_label, "trajectory": "figure8", "duration_s": DURATION, "dt_s": 1e-3,
        "quick": quick, "results": records, "compile_all_controllers_s": compile_all,
        "step_sizes": step_sizes,
        "baselines": baselines, "numba_skipped": numba_skipped,
        "speedup_over_baselines": speedups,
        "gradient_over_forward": ratios,
        "wall_s": time.perf_counter() - t_start,
    }
    os.makedirs(os.path.dirname(out_file) or ".", exist_ok=True)
    atomic_write(out_file, json.dumps(result, indent=1))
    plot_rates(records, os.path.splitext(out_file)[0] + ".png")
    Progress(progress).say(f"wrote {out_file} in {result['wall_s']:.0f} s")
    return result
