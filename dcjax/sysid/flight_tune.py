"""Tuning a vehicle's firmware controller through its replayed flights (docs/tune.md): the
flights loaded and split, the parameters set by firmware name, the batch of every training
flight × plant flown as it is and with the added Δ_η, the penalised objective and its
forward-mode gradient, the optimisation, and the scores (predicted RMSE and Δ_η margin per
flight and plant). `dcjax tune` (`dcjax.commands.tune_flights`) parses the config into a
`FlightTuneSpec`, runs these and writes the outputs.
"""

from __future__ import annotations

import dataclasses
import fnmatch
import math
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import optax

from dcjax.errors import DcjaxError
from dcjax.sim import runner
from dcjax.sim.closed_loop import rollout, rollout_positions, stack
from dcjax.sim.firmware_trace import at_samples, sample_weights
from dcjax.sysid.replay import (
    ReplaySpec,
    flight_gains,
    log_name,
    setpoint_track,
    start_memories,
)
from dcjax.sysid.replaylog import load_replay_flight

PENALTY = 100.0          # the constraint's weight, relative to the objective at the start


@dataclasses.dataclass(frozen=True)
class FlightTuneSpec:
    """A tune through replayed flights, as `dcjax.commands.tune_flights.parse_flight_tune`
    reads it from a config."""

    name: str
    replay: ReplaySpec
    replay_path: str
    controller: str
    train: tuple           # shell patterns of log names trained on
    free: tuple            # the independent free parameters (firmware names)
    ties: dict             # a parameter → the free parameter whose value it shares
    bounds: dict           # free parameter → (low, high)
    floor_s: float         # s added to Δ_η at which the RMSE may grow by at most `growth`
    growth: float
    grid: np.ndarray       # the added Δ_η at which the reported margins are flown
    front: tuple           # the floors re-solved for the front
    optimizer: dict
    raw: dict


@dataclasses.dataclass(frozen=True)
class TuneFlight:
    """One flight ready for the batch: its log name, split, gains as flown (its battery), its
    `SetpointTrack` and the log's samples (times from the segment's start, setpoint)."""

    log: str
    split: str
    ctrl: object
    track: object
    t: np.ndarray
    setpoint: np.ndarray


# ---- parameters ---------------------------------------------------------------------------------

def parameter_value(ctrl, pname: str) -> float:
    """A firmware controller's parameter, by its firmware name."""
    field, axis = type(ctrl).parameters[pname]
    value = getattr(ctrl, field)
    return float(value if axis is None else value[axis])


def set_parameters(ctrl, values: dict):
    """ctrl with parameters set by firmware name to (possibly traced) values."""
    table = type(ctrl).parameters
    fields = {}
    for pname, value in values.items():
        field, axis = table[pname]
        current = fields.get(field, getattr(ctrl, field))
        value = jnp.asarray(value, current.dtype)
        fields[field] = value if axis is None else current.at[axis].set(value)
    return dataclasses.replace(ctrl, **fields)


def all_values(spec: FlightTuneSpec, free_values: dict) -> dict:
    """Every tuned parameter's value: the free ones and those that share them."""
    return {**free_values, **{p: free_values[other] for p, other in spec.ties.items()}}


def decode(theta, spec: FlightTuneSpec) -> dict:
    """θ (k,), each in [0, 1] → the free parameters' values, low + (high − low)·θ."""
    return {p: spec.bounds[p][0] + (spec.bounds[p][1] - spec.bounds[p][0]) * theta[k]
            for k, p in enumerate(spec.free)}


def encode(values: dict, spec: FlightTuneSpec) -> np.ndarray:
    """Inverse of `decode`."""
    return np.asarray([(float(values[p]) - spec.bounds[p][0])
                       / (spec.bounds[p][1] - spec.bounds[p][0]) for p in spec.free])


# ---- the flights and the batch ------------------------------------------------------------------

def tune_flights(spec: FlightTuneSpec) -> list[TuneFlight]:
    """The controller's flights of the replay config, loaded and split; one that cannot be
    re-flown is left out with a warning, as replay leaves it out."""
    flights = []
    for entry, controller in zip(spec.replay.flights, spec.replay.flight_controllers):
        f = load_replay_flight(entry.path, spec.replay.fmt, entry.start, entry.stop, controller)
        if f.excluded is not None:
            warnings.warn(f"{log_name(f)}: excluded: {f.excluded}", stacklevel=2)
        elif f.controller == spec.controller:
            flights.append(f)
    if not flights:
        raise DcjaxError(f"the replay config {spec.replay.name!r} has no {spec.controller} "
                         f"flight to tune")
    n = max(f.t.shape[0] for f in flights)
    ctrls = flight_gains(spec.replay, spec.controller, flights)
    memories = start_memories(spec.replay, spec.controller, flights)
    out = []
    for f, ctrl, memory in zip(flights, ctrls, memories):
        log = log_name(f)
        split = "train" if any(fnmatch.fnmatch(log, p) for p in spec.train) else "test"
        out.append(TuneFlight(log=log, split=split, ctrl=ctrl,
                              track=setpoint_track(f, n, memory["position_integral"],
                                                   spec.replay.estimate),
                              t=f.t - f.t[0], setpoint=f.setpoint))
    if not any(f.split == "train" for f in out):
        raise DcjaxError(f"train = {list(spec.train)} matches none of the {spec.controller} "
                         f"flights: {[f.log for f in out]}")
    return out


def plants_of(replay: ReplaySpec) -> list[tuple[str, object]]:
    """(label, Vehicle) of the replay's plant and its candidates, under one name (a static
    field), so that they batch together; their loop rates must agree."""
    plants = [(replay.vehicle_label, replay.vehicle), *replay.plants]
    rates = lambda v: (v.position_hz, v.attitude_hz, v.mixer_hz)  # noqa: E731
    for label, plant in plants[1:]:
        if rates(plant) != rates(replay.vehicle):
            raise DcjaxError(f"plant {label!r} runs its loops at {rates(plant)} Hz, the "
                             f"vehicle at {rates(replay.vehicle)} Hz: a tune batches plants "
                             f"of one loop timing")
    return [(label, dataclasses.replace(plant, name=replay.vehicle.name))
            for label, plant in plants]


def with_mixer_delay(vehicle, added: float):
    """The plant with `added` s more Δ_η (the margin's what-if)."""
    return dataclasses.replace(vehicle, mixer_delay=vehicle.mixer_delay + added)


@dataclasses.dataclass(frozen=True)
class Batch:
    """Rows (plant × flight), padded to the device count: vehicles, the same plus the added
    Δ_η, gains as flown, tracks, the log samples' interpolation (index, weight), setpoints and
    mask, and each real row's weight in the mean."""

    vehicles: object
    delayed: object
    ctrls: object
    tracks: object
    index: np.ndarray
    weight: np.ndarray
    setpoint: np.ndarray
    mask: np.ndarray
    row_weight: np.ndarray
    rows: int


def make_batch(flights: list[TuneFlight], plants: list, added: float, config,
               n_devices: int = 1) -> Batch:
    """Every plant × flight as one row of the loss's batch, the delayed twin with `added` s
    more Δ_η, padded to a multiple of `n_devices`."""
    pairs = [(p, f) for _, p in plants for f in flights]
    size = runner.padded_size(len(pairs), n_devices)
    steps = int(round(config.duration / config.dt))
    samples = max(f.t.shape[0] for f in flights)
    index = np.zeros((size, samples), np.int64)
    weight = np.zeros((size, samples))
    setpoint = np.zeros((size, samples, 3))
    mask = np.zeros((size, samples))
    for r in range(size):              # padding rows repeat the last row, at weight 0
        f = pairs[min(r, len(pairs) - 1)][1]
        i, w = sample_weights(config.dt, steps, f.t)
        k = f.t.shape[0]
        index[r, :k], weight[r, :k], setpoint[r, :k], mask[r, :k] = i, w, f.setpoint, 1.0
    row_weight = np.where(np.arange(size) < len(pairs), 1.0 / len(pairs), 0.0)
    pad = lambda tree: runner.pad_rows(tree, size)  # noqa: E731
    return Batch(vehicles=pad(stack([p for p, _ in pairs])),
                 delayed=pad(stack([with_mixer_delay(p, added) for p, _ in pairs])),
                 ctrls=pad(stack([f.ctrl for _, f in pairs])),
                 tracks=pad(stack([f.track for _, f in pairs])), index=index, weight=weight,
                 setpoint=setpoint, mask=mask, row_weight=row_weight, rows=len(pairs))


def sampled_rmse(positions, index, weight, setpoint, mask):
    """The replay's predicted RMSE: the position at the log's samples (linear between physics
    steps, `firmware_trace.sample_weights`) against the setpoint, RMS over the samples."""
    sq = jnp.sum((at_samples(positions, index, weight) - setpoint) ** 2, axis=-1) * mask
    return jnp.sqrt(jnp.sum(sq) / jnp.sum(mask))


def make_loss(spec: FlightTuneSpec, config):
    """The penalised objective of θ over a `Batch`'s data: (loss, (objective, worst growth
    ratio over the real rows)). `scale`: the objective at the start, the penalty's unit."""
    positions = jax.vmap(lambda v, c, t: rollout_positions(v, c, t, config))
    forward = jax.vmap(lambda v, c, t: rollout(v, c, t, config))

    def loss(theta, scale, vehicles, delayed, ctrls, tracks, index, weight, setpoint, mask,
             row_w):
        values = all_values(spec, decode(theta, spec))
        gains = jax.vmap(lambda c: set_parameters(c, values))(ctrls)
        metrics, pos = positions(vehicles, gains, tracks)
        rmse = jax.vmap(sampled_rmse)(pos, index, weight, setpoint, mask)
        objective = jnp.sum(row_w * rmse)
        ratio = forward(delayed, gains, tracks).rmse / metrics.rmse
        excess = jnp.where(row_w > 0, jnp.maximum(ratio - spec.growth, 0.0), 0.0)
        penalty = PENALTY * scale * jnp.sum(excess ** 2)
        worst = jnp.max(jnp.where(row_w > 0, ratio, -jnp.inf))
        return objective + penalty, (objective, worst)

    return loss


def batch_args(batch: Batch) -> tuple:
    """A `Batch` as the loss's data arguments, in order."""
    return (batch.vehicles, batch.delayed, batch.ctrls, batch.tracks, batch.index, batch.weight,
            batch.setpoint, batch.mask, batch.row_weight)


def value_and_grad(loss):
    """(loss, aux) and ∂loss/∂θ by forward mode: one jvp per free parameter, vmapped."""
    def fn(theta, *data):
        basis = jnp.eye(theta.shape[0], dtype=theta.dtype)
        at = lambda th: loss(th, *data)  # noqa: E731
        (values, aux), (derivs, _) = jax.vmap(
            lambda v: jax.jvp(at, (theta,), (v,)))(basis)
        return values[0], jax.tree.map(lambda x: x[0], aux), derivs

    return fn


def compile_step(spec: FlightTuneSpec, config, devices=None):
    """f(θ, scale, *batch_args) → (loss, (objective, worst ratio), gradient), jitted with the
    batch sharded over the devices: one program for every floor (only the data changes)."""
    return runner.sharded_jit(value_and_grad(make_loss(spec, config)),
                              (False, False) + (True,) * 9, devices)


# ---- the optimisation ---------------------------------------------------------------------------

def optimise(spec: FlightTuneSpec, step, theta0, progress, label: str,
             iterations: int) -> dict:
    """Adam on the penalised loss from θ0: the best iterate whose worst growth ratio meets the
    floor (None: no iterate met it), and the history. `progress`: a
    `dcjax.commands.outputs.Progress` (its bar)."""
    opt = spec.optimizer
    schedule = optax.cosine_decay_schedule(opt["learning_rate"], iterations, alpha=0.05)
    optimizer = optax.apply_if_finite(
        optax.chain(optax.clip_by_global_norm(opt["clip_norm"]), optax.adam(schedule)),
        max_consecutive_errors=10)
    update = jax.jit(optimizer.update)
    theta = np.asarray(theta0, np.float64)
    state = optimizer.init(theta)
    history, best, best_margin = [], None, None
    bar = progress.bar(label, total=iterations + 1, unit="it")
    for it in range(iterations + 1):
        loss, (objective, worst), grad = step(theta)
        loss, objective, worst = float(loss), float(objective), float(worst)
        values = {p: float(v) for p, v in decode(theta, spec).items()}
        finite = math.isfinite(loss) and bool(np.all(np.isfinite(np.asarray(grad))))
        meets = finite and worst <= spec.growth
        history.append({"iteration": it, "loss": loss if math.isfinite(loss) else None,
                        "rmse_m": objective if math.isfinite(objective) else None,
                        "worst_growth": worst if math.isfinite(worst) else None,
                        "meets_floor": meets, **values})
        if meets and (best is None or objective < best["rmse_m"]):
            best = {"theta": theta.copy(), "rmse_m": objective, "worst_growth": worst,
                    "values": values}
        if finite and (best_margin is None or worst < best_margin[0]):
            best_margin = (worst, values)
        bar.set_postfix(rmse_cm=f"{objective * 100:.2f}", growth=f"{worst:.3f}")
        bar.update(1)
        if it == iterations:
            break
        updates, state = update(jnp.asarray(grad), state, jnp.asarray(theta))
        # projected onto the bounds: a parameter may start at one (a lead of 0) and leave it
        theta = np.clip(np.asarray(optax.apply_updates(jnp.asarray(theta), updates)), 0.0, 1.0)
    bar.close()
    return {"best": best, "history": history, "least_growth": best_margin}


# ---- scoring: RMSE and margins per flight and plant ---------------------------------------------

def score(flights: list[TuneFlight], plants: list, values: dict, grid: np.ndarray,
          growth: float, config) -> dict:
    """Each flight under each plant at the given parameter values: the predicted RMSE (the
    replay's; None: diverged), and its Δ_η margin, the added Δ_η at which the what-if RMSE
    first grows by `growth` (linear between the grid's values; None beyond the grid, 0 for a
    flight that diverges as it is)."""
    pairs = [(label, p, f) for label, p in plants for f in flights]
    ctrls = [set_parameters(f.ctrl, values) for _, _, f in pairs]
    steps = int(round(config.duration / config.dt))
    metrics, pos = runner.run_batch(stack([p for _, p, _ in pairs]), stack(ctrls),
                                    stack([f.track for _, _, f in pairs]), config,
                                    trace="positions")
    rmse = []
    for k, (_, _, f) in enumerate(pairs):
        i, w = sample_weights(config.dt, steps, f.t)
        rmse.append(float(sampled_rmse(np.asarray(pos[k]), i, w, f.setpoint,
                                       np.ones(len(f.t)))))
    rows = [(k, d) for k in range(len(pairs)) for d in grid[1:]]
    whatif = runner.run_batch(stack([with_mixer_delay(pairs[k][1], d) for k, d in rows]),
                              stack([ctrls[k] for k, _ in rows]),
                              stack([pairs[k][2].track for k, _ in rows]), config)
    ratio = (np.asarray(whatif.rmse).reshape(len(pairs), len(grid) - 1)
             / np.asarray(metrics.rmse)[:, None])
    ratio = np.where(np.asarray(whatif.diverged).reshape(ratio.shape), np.inf, ratio)
    out = {}
    for k, (label, _, f) in enumerate(pairs):
        out.setdefault(f.log, {})[label] = {
            "rmse_m": None if metrics.diverged[k] else rmse[k],
            # a flight that diverges as it is has no margin at all
            "margin_s": 0.0 if metrics.diverged[k] else crossing(grid, ratio[k], growth)}
    return out


def crossing(grid: np.ndarray, ratio: np.ndarray, growth: float):
    """The added Δ_η at which the ratio (at grid[1:]; 1 at grid[0]) first reaches `growth`,
    linear between grid values; None when it stays below on the grid."""
    values = np.concatenate([[1.0], ratio])
    for j in range(1, len(values)):
        if values[j] >= growth:
            if not np.isfinite(values[j]):
                return float(grid[j - 1])
            u = (growth - values[j - 1]) / (values[j] - values[j - 1])
            return float(grid[j - 1] + u * (grid[j] - grid[j - 1]))
    return None


def worst_margin(scores: dict, logs: list, labels: list):
    """The smallest margin over the flights and plants (None: every one beyond the grid)."""
    known = [scores[log][lb]["margin_s"] for log in logs for lb in labels
             if scores[log][lb]["margin_s"] is not None]
    return min(known) if known else None


def mean_worst_rmse(scores: dict, logs: list, labels: list):
    """The mean over the flights of each one's largest RMSE over the plants (None: one
    diverged)."""
    worst = [max(scores[log][lb]["rmse_m"] for lb in labels)
             if all(scores[log][lb]["rmse_m"] is not None for lb in labels) else None
             for log in logs]
    return None if None in worst else float(np.mean(worst))


def meets(margin, floor: float) -> bool:
    return margin is None or margin >= floor - 1e-12
