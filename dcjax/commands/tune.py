"""`dcjax tune`: gradient descent (optax) on tracking RMSE through the differentiable rollout.

What the tuner can and cannot tell apart. (5.14) and (5.17) use the compensator estimates only
through the lead times τ_f = Λ_f⁻¹ + Δ_f (xy and z) and τ_η = Λ_η⁻¹ + Δ_η: ∂L/∂Λ⁻¹ = ∂L/∂Δ
exactly, so no rollout can separate a lag from a transport delay. The tuner therefore optimises
the three lead times (and, optionally, gain scales); it reports raw parameters by keeping each
Δ at its known starting value and assigning the rest of the lead to Λ⁻¹.

Parameterisation: every free value is exp(log_low + (log_high - log_low)·sigmoid(θ)), positive
and inside its bounds by construction, and scale-free in θ.

Gradients: forward mode (`jax.jvp` over the few free parameters, vmapped) by default: memory
stays that of a forward rollout whatever the horizon, and with k ≤ 7 parameters it costs about
k+1 forward passes. Reverse mode (`gradient = "reverse"`) rematerialises each position-loop tick
(`jax.checkpoint`), for many parameters. Steps are clipped by global norm, and a step whose loss
or gradient is non-finite is skipped (optax.apply_if_finite).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax

from dcjax.commands.config import (
    SIM_KEYS,
    parse_int,
    parse_name,
    parse_range,
    parse_sim_config,
    parse_trajectory_set,
    parse_vehicle,
)
from dcjax.commands.outputs import (
    Progress,
    atomic_write,
    config_name,
    provenance,
    pyplot,
    read_toml,
    save_figure,
    writable_folder,
)
from dcjax.commands.sizing import DEFAULT_MAX_MEMORY_GB, Size, check_size, gradient_size
from dcjax.errors import DcjaxError, check_choice, check_keys, check_number
from dcjax.model.controllers import Controller, controller, known_compensation, lead_times
from dcjax.model.trajectory import make_trajectory
from dcjax.model.vehicle import Vehicle, scale_delays
from dcjax.sim import runner
from dcjax.sim.clock import SimConfig, capacities_for_all, check_delays
from dcjax.sim.closed_loop import rollout, stack

LEAD_PARAMS = ("lead_f_xy", "lead_f_z", "lead_eta")
GAIN_PARAMS = ("kp_scale", "kv_scale", "kq_scale", "k_omega_scale")
TUNABLE = {"pos_dc": ("lead_f_xy", "lead_f_z"), "mixer_dc": ("lead_eta",),
           "comb_dc": LEAD_PARAMS}
DEFAULT_BOUNDS = {"lead_f_xy": (0.002, 0.5), "lead_f_z": (0.002, 0.5), "lead_eta": (0.002, 0.5),
                  "kp_scale": (0.5, 2.0), "kv_scale": (0.5, 2.0), "kq_scale": (0.5, 2.0),
                  "k_omega_scale": (0.5, 2.0)}
TOP_KEYS = {"name", "description", "vehicle", "controller", "plant", "train", "test", "free",
            "bounds", "optimizer", "gradient", "seed"} | set(SIM_KEYS)
PLANT_KEYS = ("position_delay", "mixer_delay", "motor_gain")


@dataclasses.dataclass(frozen=True)
class TuneSpec:
    name: str
    vehicle: str          # label: a preset name or a vehicle file, as written
    base: Vehicle         # the vehicle the controller is built for (nominal compensation)
    controller: str
    plants: list          # true plants (Vehicle), one or several (robust tune)
    train: list           # Trajectory list
    test: list
    free: tuple
    bounds: dict
    optimizer: dict
    gradient: str
    config: SimConfig
    raw: dict


def _plants(raw_plant, base: Vehicle, seed: int) -> list:
    """The true plant(s): [plant] fixed values (delay_scale scales every delay-like value),
    or, with [plant.random], `samples` draws around them (a robust tune)."""
    if not isinstance(raw_plant, dict):
        raise DcjaxError(f"[plant] must be a table, got {raw_plant!r}")
    plant_cfg = dict(raw_plant)
    check_keys("[plant]", plant_cfg, {"delay_scale", "random", *PLANT_KEYS})
    randoms = plant_cfg.pop("random", None)
    fixed = {k: check_number(f"plant.{k}", v, positive=(k in ("delay_scale", "motor_gain")))
             for k, v in plant_cfg.items()}
    for k in ("position_delay", "mixer_delay"):
        if fixed.get(k, 0.0) < 0:
            raise DcjaxError(f"plant.{k} must be >= 0 s, got {fixed[k]}")
    scale = fixed.pop("delay_scale", 1.0)
    dtype = base.mass.dtype
    true = scale_delays(dataclasses.replace(base, **{k: jnp.asarray(v, dtype)
                                                     for k, v in fixed.items()}), scale)
    if randoms is None:
        return [true]
    if not isinstance(randoms, dict):
        raise DcjaxError(f"[plant.random] must be a table, got {randoms!r}")
    if "seed" in randoms:
        raise DcjaxError("plant.random.seed is the old spelling: set the top-level seed")
    check_keys("[plant.random]", randoms, {"samples", *PLANT_KEYS})
    n = parse_int("plant.random.samples", randoms.get("samples"), minimum=1)
    rng = np.random.default_rng(seed)
    draws = {key: parse_range(f"plant.random.{key}", randoms[key], minimum=0.0,
                              positive=key == "motor_gain",
                              unit="1/s" if key == "motor_gain" else "s").sample(n, rng)
             for key in PLANT_KEYS if key in randoms}
    if not draws:
        raise DcjaxError(f"[plant.random] draws nothing: give a range for one of {list(PLANT_KEYS)}")
    return [dataclasses.replace(true, **{k: jnp.asarray(v[i], dtype) for k, v in draws.items()})
            for i in range(n)]


OPTIMIZER_DEFAULTS = {"name": "adam", "learning_rate": 0.1, "iterations": 60,
                      "schedule": "cosine", "clip_norm": 1.0}
OPTIMIZER_KEYS = set(OPTIMIZER_DEFAULTS)


def parse_tune(raw: dict, name: str = "tune", config_dir: str = ".") -> TuneSpec:
    """Validate a tune config (a dict as read from TOML). Raises DcjaxError."""
    check_keys("the tune config", raw, TOP_KEYS, sections={"optimizer": OPTIMIZER_KEYS})
    vname, base = parse_vehicle("vehicle", raw.get("vehicle", "crazyflie"), config_dir)
    cname = check_choice("controller", raw.get("controller", "comb_dc"), tuple(TUNABLE))
    seed = parse_int("seed", raw.get("seed", 0))
    plants = _plants(raw.get("plant", {}), base, seed)
    free = raw.get("free", list(TUNABLE[cname]))
    if not isinstance(free, list) or not free:
        raise DcjaxError(f"free must be a non-empty list of parameters, got {free!r}")
    free = tuple(check_choice("free entry", p, TUNABLE[cname] + GAIN_PARAMS) for p in free)
    bounds = {p: DEFAULT_BOUNDS[p] for p in free}
    raw_bounds = raw.get("bounds", {})
    if not isinstance(raw_bounds, dict):
        raise DcjaxError(f"[bounds] must be a table, got {raw_bounds!r}")
    for p, b in raw_bounds.items():
        check_choice("bounds key", p, free)
        r = parse_range(f"bounds.{p}", b, positive=True)
        if not r.low < r.high:
            raise DcjaxError(f"bounds.{p}: low ({r.low:g}) must be < high ({r.high:g})")
        bounds[p] = (r.low, r.high)
    opt = dict(OPTIMIZER_DEFAULTS)
    opt_raw = raw.get("optimizer", {})
    check_keys("[optimizer]", opt_raw, opt)
    opt.update(opt_raw)
    check_choice("optimizer.name", opt["name"], ("adam", "sgd"))
    check_choice("optimizer.schedule", opt["schedule"], ("constant", "cosine"))
    check_number("optimizer.learning_rate", opt["learning_rate"], positive=True)
    check_number("optimizer.clip_norm", opt["clip_norm"], positive=True)
    parse_int("optimizer.iterations", opt["iterations"], minimum=1)
    gradient = check_choice("gradient", raw.get("gradient", "forward"), ("forward", "reverse"))
    train = [make_trajectory(**leaves) for leaves in
             parse_trajectory_set("train", raw.get("train", {}))]
    test = [make_trajectory(**leaves) for leaves in
            parse_trajectory_set("test", raw.get("test", {}))]
    config = parse_sim_config(raw, checkpoint=gradient == "reverse")
    config = capacities_for_all(plants, config)
    return TuneSpec(name=parse_name(raw, name), vehicle=vname, base=base, controller=cname,
                    plants=plants, train=train, test=test, free=free,
                    bounds=bounds, optimizer=opt, gradient=gradient, config=config, raw=raw)


def load_tune(path: str) -> TuneSpec:
    """Read and validate a tune TOML file."""
    return parse_tune(read_toml(path, "tune"), name=config_name(path),
                      config_dir=os.path.dirname(os.path.abspath(path)))


def decode(theta, spec: TuneSpec) -> dict:
    """Unconstrained θ (k,) → free parameter values, inside their bounds."""
    out = {}
    for k, p in enumerate(spec.free):
        lo, hi = (math.log(b) for b in spec.bounds[p])
        out[p] = jnp.exp(lo + (hi - lo) * jax.nn.sigmoid(theta[k]))
    return out


def encode(values: dict, spec: TuneSpec):
    """Inverse of `decode` (values are clipped just inside the bounds)."""
    theta = []
    for p in spec.free:
        lo, hi = (math.log(b) for b in spec.bounds[p])
        u = (math.log(float(values[p])) - lo) / (hi - lo)
        u = min(max(u, 1e-4), 1 - 1e-4)
        theta.append(math.log(u / (1 - u)))
    return jnp.asarray(theta, spec.config.jnp_dtype)


def apply_params(ctrl: Controller, values: dict) -> Controller:
    """A controller whose lead times are `values` (the lead goes into Λ⁻¹ with Δ = 0, which
    (5.14)/(5.17) cannot tell from any other split) and whose gains are scaled."""
    tau_f, tau_eta = lead_times(ctrl)
    lead_xy = values.get("lead_f_xy", tau_f[..., 0])
    lead_z = values.get("lead_f_z", tau_f[..., 1])
    lead_eta = values.get("lead_eta", tau_eta)
    changes = {}
    if "lead_f_xy" in values or "lead_f_z" in values:
        changes.update(comp_lambda_f=jnp.stack([1.0 / lead_xy, 1.0 / lead_z], -1),
                       comp_delta_f=jnp.zeros_like(ctrl.comp_delta_f))
    if "lead_eta" in values:
        changes.update(comp_lambda_eta=1.0 / lead_eta,
                       comp_delta_eta=jnp.zeros_like(ctrl.comp_delta_eta))
    for p, field in (("kp_scale", "kp"), ("kv_scale", "kv"), ("kq_scale", "kq"),
                     ("k_omega_scale", "k_omega")):
        if p in values:
            changes[field] = getattr(ctrl, field) * values[p]
    return dataclasses.replace(ctrl, **changes)


def initial_values(spec: TuneSpec, ctrl: Controller) -> dict:
    tau_f, tau_eta = lead_times(ctrl)
    start = {"lead_f_xy": float(tau_f[0]), "lead_f_z": float(tau_f[1]),
             "lead_eta": float(tau_eta)}
    return {p: start.get(p, 1.0) for p in spec.free}


def _batch(spec: TuneSpec, trajs, n_devices: int):
    """All (plant, trajectory) pairs of a set, stacked and padded to a multiple of the device
    count, with the weights of the mean (1/n on real rows, 0 on padding)."""
    pairs = [(p, t) for p in spec.plants for t in trajs]
    n = len(pairs)
    size = runner.padded_size(n, n_devices)
    vehicles, trajectories = runner.pad_rows((stack([p for p, _ in pairs]),
                                              stack([t for _, t in pairs])), size)
    weights = np.where(np.arange(size) < n, 1.0 / n, 0.0).astype(spec.config.dtype)
    return vehicles, trajectories, weights


def make_loss(spec: TuneSpec, ctrl0: Controller, trajs, devices=None):
    """Mean tracking RMSE (m) over plants × trajectories as a function of θ, and its data:
    `loss(theta, *data)`, the batch sharded over the devices."""
    devices = runner.devices_of(devices)
    vehicles, trajectories, weights = _batch(spec, trajs, len(devices))
    check_delays(vehicles, spec.config)
    batched = jax.vmap(lambda v, c, t: rollout(v, c, t, spec.config), in_axes=(0, None, 0))

    def loss(theta, vehicles, trajectories, weights):
        m = batched(vehicles, apply_params(ctrl0, decode(theta, spec)), trajectories)
        return jnp.sum(weights * m.rmse)

    return loss, (vehicles, trajectories, weights)


def compile_loss(fn, data, devices=None):
    """`fn(theta, *data)` jitted with θ replicated and the batch sharded: returns f(θ)."""
    program = runner.sharded_jit(fn, (False, True, True, True), devices)
    return lambda theta: program(theta, *data)


def value_and_grad(loss, gradient: str):
    """Loss and gradient by forward mode (vmapped jvp over the basis) or reverse mode."""
    if gradient == "reverse":
        return jax.value_and_grad(loss)

    def fwd(theta, *data):
        basis = jnp.eye(theta.shape[0], dtype=theta.dtype)
        at = lambda th: loss(th, *data)  # noqa: E731
        values, derivs = jax.vmap(lambda v: jax.jvp(at, (theta,), (v,)))(basis)
        return values[0], derivs

    return fwd


def _optimizer(opt: dict):
    lr = opt["learning_rate"]
    schedule = (optax.cosine_decay_schedule(lr, opt["iterations"], alpha=0.05)
                if opt["schedule"] == "cosine" else optax.constant_schedule(lr))
    base = optax.adam(schedule) if opt["name"] == "adam" else optax.sgd(schedule)
    return optax.apply_if_finite(optax.chain(optax.clip_by_global_norm(opt["clip_norm"]), base),
                                 max_consecutive_errors=10)


def report_params(ctrl: Controller, values: dict, known: Controller) -> tuple[dict, dict]:
    """Raw parameters (Δ kept at the known value, Λ⁻¹ the rest of the lead) and lead times."""
    tuned = apply_params(ctrl, values)
    tau_f, tau_eta = (np.asarray(x, np.float64) for x in lead_times(tuned))
    d_f, d_eta = float(known.comp_delta_f), float(known.comp_delta_eta)
    inv = lambda x: (1.0 / x) if x > 0 else float("inf")  # noqa: E731
    raw = {"comp_lambda_f_xy": inv(tau_f[0] - d_f), "comp_lambda_f_z": inv(tau_f[1] - d_f),
           "comp_delta_f": d_f, "comp_lambda_eta": inv(float(tau_eta) - d_eta),
           "comp_delta_eta": d_eta}
    for p in GAIN_PARAMS:
        if p in values:
            raw[p] = float(values[p])
    leads = {"lead_f_xy": float(tau_f[0]), "lead_f_z": float(tau_f[1]),
             "lead_eta": float(tau_eta)}
    return raw, leads


def _save_state(path, it, theta, state, history, best):
    atomic_write(path, json.dumps({
        "iteration": it, "theta": np.asarray(theta).tolist(),
        "opt_state": [np.asarray(x).tolist() for x in jax.tree.leaves(state)],
        "history": history, "best_value": best[0] if math.isfinite(best[0]) else None,
        "best_theta": np.asarray(best[1]).tolist()}))


def _load_state(path, theta, state):
    with open(path) as f:
        saved = json.load(f)
    leaves, treedef = jax.tree.flatten(state)
    if len(saved["opt_state"]) != len(leaves):
        raise DcjaxError(f"{path} was written by a different optimiser; delete it to restart")
    restored = jax.tree.unflatten(treedef, [jnp.asarray(v, dtype=x.dtype).reshape(x.shape)
                                            for v, x in zip(saved["opt_state"], leaves)])
    best_value = saved["best_value"] if saved["best_value"] is not None else math.inf
    return (saved["iteration"] + 1, jnp.asarray(saved["theta"], theta.dtype), restored,
            saved["history"], (best_value, jnp.asarray(saved["best_theta"], theta.dtype)))


_PROGRAMS: dict = {}


def tune_programs(spec: TuneSpec):
    """(nominal controller, train loss, test loss, loss-and-gradient step) for `spec`, built
    once per spec object: a resumed tune in the same process does not trace them again."""
    cached = _PROGRAMS.get(id(spec))
    if cached is not None and cached[0] is spec:
        return cached[1]
    nominal = controller(spec.controller, spec.base)   # knows the nominal delays only
    loss_fn, train_data = make_loss(spec, nominal, spec.train)
    programs = (nominal, compile_loss(loss_fn, train_data),
                compile_loss(*make_loss(spec, nominal, spec.test)),
                compile_loss(value_and_grad(loss_fn, spec.gradient), train_data))
    if len(_PROGRAMS) >= 4:
        _PROGRAMS.clear()
    _PROGRAMS[id(spec)] = (spec, programs)
    return programs


def tune(spec: TuneSpec, progress: bool = True, state_path: str | None = None,
         resume: bool = False, stop_after: int | None = None):
    """Run the optimisation. Returns the tune.json dict.

    With `state_path`, the iterate, optimiser state and history are written atomically after
    every iteration, so an interrupted tune loses at most the iteration in flight and
    `resume=True` continues it (bit-identically: the same iterates as an uninterrupted run).
    `stop_after` ends the run after that many iterations, as an interruption would (tests).
    """
    nominal, _, test_loss, step_fn = tune_programs(spec)
    optimizer = _optimizer(spec.optimizer)
    # jitted once: run op by op, apply_if_finite's lax.cond is traced and compiled again at
    # every iteration (15 compiles, ~0.2 s each, measured on a 15-iteration tune)
    update = jax.jit(optimizer.update)
    start = initial_values(spec, nominal)
    theta = np.asarray(encode(start, spec))
    state = optimizer.init(theta)
    history, t0 = [], time.perf_counter()
    best = (math.inf, theta)
    first = 0
    if state_path and os.path.exists(state_path):
        if not resume:
            raise DcjaxError(f"{state_path} holds an unfinished tune: pass --resume to continue "
                             "it, or choose another --out")
        first, theta, state, history, best = _load_state(state_path, theta, state)
    bar = Progress(progress).bar(f"tune {spec.name}", total=spec.optimizer["iterations"],
                                 initial=first, unit="it")
    compile_s = None
    for it in range(first, spec.optimizer["iterations"]):
        if stop_after is not None and it - first >= stop_after:
            return None
        t_it = time.perf_counter()
        # θ as a host array at every call: the start (NumPy) and the optimiser's iterates
        # (device arrays) would otherwise be two cache entries, two traces and compiles of
        # the step program
        value, grad = step_fn(np.asarray(theta))
        value = float(value)
        if compile_s is None:
            compile_s = time.perf_counter() - t_it
        finite = math.isfinite(value) and bool(np.all(np.isfinite(np.asarray(grad))))
        if finite and value < best[0]:
            best = (value, theta)
        values_now = {p: float(v) for p, v in decode(theta, spec).items()}
        history.append({"iteration": it, "loss_rmse_m": value if math.isfinite(value) else None,
                        "finite": finite, **values_now})
        updates, state = update(grad, state, theta)
        theta = np.asarray(optax.apply_updates(theta, updates))
        if state_path:
            _save_state(state_path, it, theta, state, history, best)
        bar.set_postfix(rmse_cm=f"{value * 100:.3f}")
        bar.update(1)
    bar.close()
    # The training loss at the last iterate and at the start, from the step program's value:
    # the same compiled program as every iteration (a separate loss program would be a second
    # compile of the same rollouts, ~1/4 of a short tune's wall time).
    final_value = float(step_fn(np.asarray(theta))[0])   # the last iterate, not yet evaluated
    if not math.isfinite(final_value) or final_value > best[0]:
        final_value, theta = best
    wall = time.perf_counter() - t0
    final_values = {p: float(v) for p, v in decode(theta, spec).items()}
    # Raw Λ, Δ are reported with Δ at its known value: the true plant's for a single plant,
    # the nominal one for a robust tune over random plants.
    known = known_compensation(nominal, spec.plants[0]) if len(spec.plants) == 1 else nominal
    theta_start = np.asarray(encode(start, spec))
    initial_rmse = {"train": float(step_fn(theta_start)[0]),
                    "test": float(test_loss(theta_start))}
    init_raw, init_leads = report_params(nominal, start, known)
    final_raw, final_leads = report_params(nominal, final_values, known)
    return {
        "name": spec.name, "provenance": provenance(spec.raw, "tune"),
        "vehicle": spec.vehicle, "controller": spec.controller,
        "free": list(spec.free), "gradient_mode": spec.gradient,
        "plants": [{"position_delay": float(p.position_delay), "mixer_delay": float(p.mixer_delay),
                    "motor_gain": float(p.motor_gain)} for p in spec.plants],
        "initial_params": init_raw, "final_params": final_raw,
        "initial_lead_times": init_leads, "final_lead_times": final_leads,
        "initial_rmse_m": initial_rmse,
        "final_rmse_m": {"train": final_value, "test": float(test_loss(np.asarray(theta)))},
        "known_plant_rmse_m": known_plant_rmse(spec, nominal, initial_rmse),
        "history": history, "iterations": spec.optimizer["iterations"],
        "wall_s": wall, "first_iteration_s_including_compile": compile_s,
        "sweep_axes": {k: [v] for k, v in final_raw.items() if k.startswith("comp_")},
        "note": "(5.14)/(5.17) see only the lead times; raw parameters assume Δ equal to the "
                "plant's known value and assign the rest of the lead to Λ⁻¹.",
    }


def known_plant_rmse(spec: TuneSpec, nominal: Controller, initial: dict | None = None) -> dict:
    """Mean RMSE (m) when every rollout's compensation is set from its own true plant (the
    oracle of docs/model.md §4's nominal rule; with random plants, each draw gets its own)."""
    out = {}
    same = all(all(np.array_equal(np.asarray(getattr(p, k)), np.asarray(getattr(spec.base, k)))
                   for k in PLANT_KEYS) for p in spec.plants)
    for label, trajs in (("train", spec.train), ("test", spec.test)):
        if same and initial is not None:
            # the plant is the nominal one, whose compensation is the tune's starting point
            out[label] = initial[label]
            continue
        pairs = [(p, t) for p in spec.plants for t in trajs]
        ctrls = stack([known_compensation(nominal, p) for p, _ in pairs])
        m = runner.run_batch(stack([p for p, _ in pairs]), ctrls, stack([t for _, t in pairs]),
                             spec.config)
        out[label] = float(np.mean(m.rmse))
    leads = [lead_times(known_compensation(nominal, p)) for p in spec.plants]
    out["lead_times"] = [{"lead_f_xy": float(f[0]), "lead_f_z": float(f[1]),
                          "lead_eta": float(e)} for f, e in leads]
    out["note"] = ("compensation set from each rollout's own true plant"
                   + (f" ({len(spec.plants)} random plants)" if len(spec.plants) > 1 else ""))
    return out


def plot_convergence(result: dict, out_file: str) -> None:
    plt = pyplot()

    hist = result["history"]
    its = [h["iteration"] for h in hist]
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4))
    ax1.plot(its, [(h["loss_rmse_m"] or np.nan) * 100 for h in hist], "o-", ms=3)
    ax1.axhline(result["known_plant_rmse_m"]["train"] * 100, color="gray", ls="--",
                label="compensation from the true plant")
    ax1.set(xlabel="iteration", ylabel="mean training RMSE [cm]",
            title=f"{result['name']}: {result['controller']} on {result['vehicle']}")
    ax1.legend(fontsize=8)
    ax1.grid(alpha=0.3)
    for p in result["free"]:
        ax2.plot(its, [h[p] * (1e3 if p.startswith("lead") else 1) for h in hist], label=p)
    ax2.set(xlabel="iteration", ylabel="lead time [ms] / gain scale", title="parameters")
    ax2.legend(fontsize=8)
    ax2.grid(alpha=0.3)
    fig.tight_layout()
    save_figure(fig, out_file, dpi=110)
    plt.close(fig)


def tune_size(spec: TuneSpec) -> Size:
    """One gradient step's rollouts (every plant × training path) and their memory."""
    return gradient_size(len(spec.plants) * len(spec.train), spec.config.duration,
                         len(spec.free), spec.gradient, spec.config.dtype)


def write_tune(result: dict, out_dir: str) -> None:
    """tune.json and convergence.png (beside a resumable tune's state)."""
    os.makedirs(out_dir, exist_ok=True)
    atomic_write(os.path.join(out_dir, "tune.json"), json.dumps(result, indent=1))
    plot_convergence(result, os.path.join(out_dir, "convergence.png"))


def tune_dtype(path: str) -> str:
    """The precision a tune config runs in: float64 through replayed flights (as replay), the
    config's dtype otherwise."""
    from dcjax.commands.tune_flights import is_flight_tune

    return "float64" if is_flight_tune(read_toml(path, "tune")) else load_tune(path).config.dtype


def run_tune_file(path: str, out_dir: str | None = None, progress: bool = True,
                  resume: bool = False, max_memory_gb: float = DEFAULT_MAX_MEMORY_GB) -> dict:
    """The `dcjax tune` command."""
    from dcjax.commands import tune_flights

    if tune_flights.is_flight_tune(read_toml(path, "tune")):
        if resume:
            raise DcjaxError("--resume continues a tune of the chapter's compensation; a tune "
                             "through replayed flights runs whole (minutes): run it again")
        return tune_flights.run_flight_tune_file(path, out_dir, progress, max_memory_gb)
    spec = load_tune(path)
    check_size(f"the tune {spec.name!r}", tune_size(spec), max_memory_gb)
    out_dir = writable_folder(out_dir or os.path.join("results", spec.name))
    os.makedirs(out_dir, exist_ok=True)
    if os.path.exists(os.path.join(out_dir, "tune.json")) and not resume:
        raise DcjaxError(f"{out_dir} already holds a finished tune (tune.json): choose another "
                         "--out or delete it")
    result = tune(spec, progress=progress, state_path=os.path.join(out_dir, "tune_state.json"),
                  resume=resume)
    write_tune(result, out_dir)
    print(f"{spec.name}: train RMSE {result['initial_rmse_m']['train'] * 100:.3f} → "
          f"{result['final_rmse_m']['train'] * 100:.3f} cm, held-out "
          f"{result['initial_rmse_m']['test'] * 100:.3f} → "
          f"{result['final_rmse_m']['test'] * 100:.3f} cm "
          f"(known-plant compensation: {result['known_plant_rmse_m']['test'] * 100:.3f} cm) "
          f"in {result['wall_s']:.1f} s; wrote {out_dir}/")
    return result
