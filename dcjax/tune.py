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

from dcjax.closed_loop import SimConfig, capacities_for, check_delays, rollout, stack
from dcjax.controllers import Controller, controller, known_compensation, lead_times
from dcjax.errors import DcjaxError, check_choice, check_keys, check_number
from dcjax.files import atomic_write, config_name, read_toml
from dcjax.trajectory import circle, family_leaves, figure_eight, make_trajectory
from dcjax.vehicle import PRESETS, scale_delays

LEAD_PARAMS = ("lead_f_xy", "lead_f_z", "lead_eta")
GAIN_PARAMS = ("kp_scale", "kv_scale", "kq_scale", "k_omega_scale")
TUNABLE = {"pos_dc": ("lead_f_xy", "lead_f_z"), "mixer_dc": ("lead_eta",),
           "comb_dc": LEAD_PARAMS}
DEFAULT_BOUNDS = {"lead_f_xy": (0.002, 0.5), "lead_f_z": (0.002, 0.5), "lead_eta": (0.002, 0.5),
                  "kp_scale": (0.5, 2.0), "kv_scale": (0.5, 2.0), "kq_scale": (0.5, 2.0),
                  "k_omega_scale": (0.5, 2.0)}
TOP_KEYS = {"name", "description", "vehicle", "controller", "duration", "plant", "train", "test",
            "free", "bounds", "optimizer", "gradient", "seed", "dtype"}


@dataclasses.dataclass(frozen=True)
class TuneSpec:
    name: str
    vehicle: str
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


def _product_trajectories(where, table):
    """families × size_scale × speed_scale around the SPEC paths (the sweep's definition)."""
    families = table.get("families")
    if not isinstance(families, list) or not families:
        raise DcjaxError(f"{where}.families must be a non-empty list")
    sizes = [check_number(f"{where}.size_scale", v, True) for v in table.get("size_scale", [1.0])]
    speeds = [check_number(f"{where}.speed_scale", v, True) for v in table.get("speed_scale", [1.0])]
    out = []
    for fam in families:
        check_choice(f"{where}.families entry", fam, ("circle", "figure8"))
        out += [make_trajectory(**family_leaves(fam, size, speed))
                for size in sizes for speed in speeds]
    return out


def _trajectory_set(where, table):
    """Either an explicit `trajectories` list or a product of families × sizes × speeds."""
    check_keys(f"[{where}]", table, {"trajectories", "families", "size_scale", "speed_scale"})
    if "trajectories" in table:
        if set(table) != {"trajectories"}:
            raise DcjaxError(f"[{where}]: give either 'trajectories' or 'families' (with "
                             "size_scale, speed_scale), not both")
        return _trajectories(where, table["trajectories"])
    return _product_trajectories(where, table)


def _trajectories(where, items):
    if not isinstance(items, list) or not items:
        raise DcjaxError(f"{where}.trajectories must be a non-empty list of tables")
    out = []
    for k, item in enumerate(items):
        if not isinstance(item, dict):
            raise DcjaxError(f"{where}.trajectories[{k}] must be a table, got {item!r}")
        family = check_choice(f"{where}.trajectories[{k}].family", item.get("family"),
                              ("circle", "figure8"))
        allowed = {"family", "radius", "period", "altitude"} if family == "circle" else {
            "family", "width", "height", "period", "altitude"}
        check_keys(f"{where}.trajectories[{k}]", item, allowed)
        kw = {key: check_number(f"{where}.trajectories[{k}].{key}", v) for key, v in item.items()
              if key != "family"}
        out.append(circle(**kw) if family == "circle" else figure_eight(**kw))
    return out


def parse_tune(raw: dict, name: str = "tune") -> TuneSpec:
    """Validate a tune config (a dict as read from TOML). Raises DcjaxError."""
    check_keys("the tune config", raw, TOP_KEYS)
    vname = check_choice("vehicle", raw.get("vehicle", "crazyflie"), PRESETS)
    cname = check_choice("controller", raw.get("controller", "comb_dc"), tuple(TUNABLE))
    base = PRESETS[vname]()
    plant_cfg = dict(raw.get("plant", {}))
    check_keys("[plant]", plant_cfg, {"delay_scale", "position_delay", "mixer_delay",
                                      "motor_gain", "random"})
    randoms = plant_cfg.pop("random", None)
    fixed = {k: check_number(f"plant.{k}", v, positive=(k in ("delay_scale", "motor_gain")))
             for k, v in plant_cfg.items()}
    for k in ("position_delay", "mixer_delay"):
        if fixed.get(k, 0.0) < 0:
            raise DcjaxError(f"plant.{k} must be >= 0 s, got {fixed[k]}")
    scale = fixed.pop("delay_scale", 1.0)
    true = scale_delays(dataclasses.replace(base, **{k: jnp.asarray(v, jnp.float32)
                                                     for k, v in fixed.items()}), scale)
    plants = [true]
    if randoms is not None:
        check_keys("[plant.random]", randoms, {"samples", "position_delay", "mixer_delay",
                                               "motor_gain", "seed"})
        n = randoms.get("samples")
        if not isinstance(n, int) or isinstance(n, bool) or n < 1:
            raise DcjaxError(f"plant.random.samples must be an integer >= 1, got {n!r}")
        rng = np.random.default_rng(randoms.get("seed", 0))
        draws = {}
        for key in ("position_delay", "mixer_delay", "motor_gain"):
            if key in randoms:
                lo, hi = randoms[key]
                lo, hi = check_number(f"plant.random.{key}[0]", lo), check_number(
                    f"plant.random.{key}[1]", hi)
                if not 0 <= lo <= hi:
                    raise DcjaxError(f"plant.random.{key} must be [low, high] with 0 <= low <= "
                                     f"high, got {randoms[key]!r}")
                draws[key] = rng.uniform(lo, hi, n)
        plants = [dataclasses.replace(true, **{k: jnp.asarray(v[i], jnp.float32)
                                               for k, v in draws.items()}) for i in range(n)]
    free = tuple(raw.get("free", TUNABLE[cname]))
    for p in free:
        check_choice("free entry", p, TUNABLE[cname] + GAIN_PARAMS)
    if not free:
        raise DcjaxError("free must name at least one parameter")
    bounds = {p: DEFAULT_BOUNDS[p] for p in free}
    for p, b in raw.get("bounds", {}).items():
        check_choice("bounds key", p, free)
        if not (isinstance(b, list) and len(b) == 2):
            raise DcjaxError(f"bounds.{p} must be [low, high], got {b!r}")
        lo, hi = check_number(f"bounds.{p}[0]", b[0], True), check_number(f"bounds.{p}[1]", b[1], True)
        if not lo < hi:
            raise DcjaxError(f"bounds.{p}: low ({lo:g}) must be < high ({hi:g})")
        bounds[p] = (lo, hi)
    opt = {"name": "adam", "learning_rate": 0.1, "iterations": 60, "schedule": "cosine",
           "clip_norm": 1.0}
    opt_raw = raw.get("optimizer", {})
    check_keys("[optimizer]", opt_raw, opt)
    opt.update(opt_raw)
    check_choice("optimizer.name", opt["name"], ("adam", "sgd"))
    check_choice("optimizer.schedule", opt["schedule"], ("constant", "cosine"))
    check_number("optimizer.learning_rate", opt["learning_rate"], positive=True)
    check_number("optimizer.clip_norm", opt["clip_norm"], positive=True)
    if not isinstance(opt["iterations"], int) or opt["iterations"] < 1:
        raise DcjaxError(f"optimizer.iterations must be an integer >= 1, got "
                         f"{opt['iterations']!r}")
    gradient = check_choice("gradient", raw.get("gradient", "forward"), ("forward", "reverse"))
    train = _trajectory_set("train", raw.get("train", {}))
    test = _trajectory_set("test", raw.get("test", {}))
    duration = check_number("duration", raw.get("duration", 10.0), positive=True)
    config = SimConfig(duration=duration, dtype=raw.get("dtype", "float32"),
                       checkpoint=gradient == "reverse")
    worst_f = max(float(p.position_delay) for p in plants)
    worst_eta = max(float(p.mixer_delay) for p in plants)
    config = capacities_for(base, config, worst_f, worst_eta)
    return TuneSpec(name=str(raw.get("name", name)), vehicle=vname, controller=cname,
                    plants=plants, train=train, test=test, free=free,
                    bounds=bounds, optimizer=opt, gradient=gradient, config=config, raw=raw)


def load_tune(path: str) -> TuneSpec:
    """Read and validate a tune TOML file."""
    return parse_tune(read_toml(path, "tune"), name=config_name(path))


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


def _batch(spec: TuneSpec, trajs):
    """All (plant, trajectory) pairs of a set, stacked."""
    pairs = [(p, t) for p in spec.plants for t in trajs]
    return stack([p for p, _ in pairs]), stack([t for _, t in pairs]), len(pairs)


def make_loss(spec: TuneSpec, ctrl0: Controller, trajs):
    """Mean tracking RMSE (m) over plants × trajectories, as a function of θ."""
    vehicles, trajectories, n = _batch(spec, trajs)
    check_delays(vehicles, spec.config)
    batched = jax.vmap(lambda v, c, t: rollout(v, c, t, spec.config), in_axes=(0, None, 0))

    def loss(theta):
        m = batched(vehicles, apply_params(ctrl0, decode(theta, spec)), trajectories)
        return jnp.mean(m.rmse)

    return loss


def value_and_grad(loss, gradient: str):
    """Loss and gradient by forward mode (vmapped jvp over the basis) or reverse mode."""
    if gradient == "reverse":
        return jax.value_and_grad(loss)

    def fwd(theta):
        basis = jnp.eye(theta.shape[0], dtype=theta.dtype)
        values, derivs = jax.vmap(lambda v: jax.jvp(loss, (theta,), (v,)))(basis)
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


def tune(spec: TuneSpec, progress: bool = True, state_path: str | None = None,
         resume: bool = False, stop_after: int | None = None):
    """Run the optimisation. Returns the tune.json dict.

    With `state_path`, the iterate, optimiser state and history are written atomically after
    every iteration, so an interrupted tune loses at most the iteration in flight and
    `resume=True` continues it (bit-identically: the same iterates as an uninterrupted run).
    `stop_after` ends the run after that many iterations, as an interruption would (tests).
    """
    nominal = controller(spec.controller, PRESETS[spec.vehicle]())   # knows nominal delays only
    known = known_compensation(nominal, spec.plants[0])             # knows the (first) true plant
    loss_fn = make_loss(spec, nominal, spec.train)
    train_loss = jax.jit(loss_fn)
    test_loss = jax.jit(make_loss(spec, nominal, spec.test))
    step_fn = jax.jit(value_and_grad(loss_fn, spec.gradient))
    optimizer = _optimizer(spec.optimizer)
    start = initial_values(spec, nominal)
    theta = encode(start, spec)
    state = optimizer.init(theta)
    history, t0 = [], time.perf_counter()
    best = (math.inf, theta)
    first = 0
    if state_path and os.path.exists(state_path):
        if not resume:
            raise DcjaxError(f"{state_path} holds an unfinished tune: pass --resume to continue "
                             "it, or choose another --out")
        first, theta, state, history, best = _load_state(state_path, theta, state)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=spec.optimizer["iterations"], initial=first, desc=f"tune {spec.name}",
                   unit="it")
    compile_s = None
    for it in range(first, spec.optimizer["iterations"]):
        if stop_after is not None and it - first >= stop_after:
            return None
        t_it = time.perf_counter()
        value, grad = step_fn(theta)
        value = float(value)
        if compile_s is None:
            compile_s = time.perf_counter() - t_it
        finite = math.isfinite(value) and bool(np.all(np.isfinite(np.asarray(grad))))
        if finite and value < best[0]:
            best = (value, theta)
        values_now = {p: float(v) for p, v in decode(theta, spec).items()}
        history.append({"iteration": it, "loss_rmse_m": value if math.isfinite(value) else None,
                        "finite": finite, **values_now})
        updates, state = optimizer.update(grad, state, theta)
        theta = optax.apply_updates(theta, updates)
        if state_path:
            _save_state(state_path, it, theta, state, history, best)
        if bar is not None:
            bar.set_postfix(rmse_cm=f"{value * 100:.3f}")
            bar.update(1)
    if bar is not None:
        bar.close()
    final_value = float(train_loss(theta))   # the last step's iterate, not yet evaluated
    if not math.isfinite(final_value) or final_value > best[0]:
        final_value, theta = best
    wall = time.perf_counter() - t0
    final_values = {p: float(v) for p, v in decode(theta, spec).items()}
    init_raw, init_leads = report_params(nominal, start, known)
    final_raw, final_leads = report_params(nominal, final_values, known)
    known_values = dict(zip(("lead_f_xy", "lead_f_z", "lead_eta"),
                            [float(x) for x in np.asarray(lead_times(known)[0])]
                            + [float(lead_times(known)[1])]))
    known_theta = encode({p: known_values.get(p, 1.0) for p in spec.free}, spec)
    return {
        "name": spec.name, "vehicle": spec.vehicle, "controller": spec.controller,
        "free": list(spec.free), "gradient_mode": spec.gradient,
        "plants": [{"position_delay": float(p.position_delay), "mixer_delay": float(p.mixer_delay),
                    "motor_gain": float(p.motor_gain)} for p in spec.plants],
        "initial_params": init_raw, "final_params": final_raw,
        "initial_lead_times": init_leads, "final_lead_times": final_leads,
        "initial_rmse_m": {"train": float(train_loss(encode(start, spec))),
                           "test": float(test_loss(encode(start, spec)))},
        "final_rmse_m": {"train": final_value, "test": float(test_loss(theta))},
        "known_plant_rmse_m": {"train": float(train_loss(known_theta)),
                               "test": float(test_loss(known_theta)),
                               "lead_times": known_values},
        "history": history, "iterations": spec.optimizer["iterations"],
        "wall_s": wall, "first_iteration_s_including_compile": compile_s,
        "sweep_axes": {k: [v] for k, v in final_raw.items() if k.startswith("comp_")},
        "note": "(5.14)/(5.17) see only the lead times; raw parameters assume Δ equal to the "
                "plant's known value and assign the rest of the lead to Λ⁻¹.",
    }


def plot_convergence(result: dict, out_file: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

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
    fig.savefig(out_file, dpi=110)
    plt.close(fig)


def run_tune_file(path: str, out_dir: str | None = None, progress: bool = True,
                  resume: bool = False) -> dict:
    """The `dcjax tune` command."""
    spec = load_tune(path)
    out_dir = out_dir or os.path.join("results", spec.name)
    os.makedirs(out_dir, exist_ok=True)
    if os.path.exists(os.path.join(out_dir, "tune.json")) and not resume:
        raise DcjaxError(f"{out_dir} already holds a finished tune (tune.json): choose another "
                         "--out or delete it")
    result = tune(spec, progress=progress, state_path=os.path.join(out_dir, "tune_state.json"),
                  resume=resume)
    atomic_write(os.path.join(out_dir, "tune.json"), json.dumps(result, indent=1))
    plot_convergence(result, os.path.join(out_dir, "convergence.png"))
    print(f"{spec.name}: train RMSE {result['initial_rmse_m']['train'] * 100:.3f} → "
          f"{result['final_rmse_m']['train'] * 100:.3f} cm, held-out "
          f"{result['initial_rmse_m']['test'] * 100:.3f} → "
          f"{result['final_rmse_m']['test'] * 100:.3f} cm "
          f"(true-plant compensation: {result['known_plant_rmse_m']['test'] * 100:.3f} cm) "
          f"in {result['wall_s']:.1f} s; wrote {out_dir}/")
    return result
