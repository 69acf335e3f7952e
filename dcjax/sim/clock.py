"""The clock: static settings, the loop structure, and every seconds ↔ ticks conversion.

Host-side (plain Python and NumPy on concrete values), but for `delays_in_ticks`: the traced
loop in `dcjax.sim.closed_loop` asks this module how many physics steps make a loop tick, how
large its ring buffers are and how many ticks each delay is, and the boundaries ask it whether
a delay fits. There is one tolerance for
calling a ratio whole, `dcjax.model.delay.TICK_TOL`, shared with the traced delay split there.

Delay semantics (docs/model.md §3). A packet sent at t arrives at t + Δ.
- "exact" (default): a sampling consumer (the attitude loop, for Δ_f) uses a packet from its
  first tick at or after the arrival, i.e. Δ_f rounded *up* to whole attitude ticks; the motors
  (for Δ_η) switch to a command at its arrival instant inside the physics step, solved exactly,
  so the rollout is continuous in Δ_η.
- "interpolate": a fractional delay reads the linear blend of the two neighbouring taps. It is
  a delay plus a smoothing filter, so the rollout itself is smooth in Δ_f. The exact read is
  piecewise constant in Δ_f; its gradient there is the interpolating read's slope
  (`dcjax.model.delay.arrival_read`).
At whole ticks the two are identical.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from dcjax.errors import (
    DcjaxError,
    check_choice,
    check_positive,
    check_scalar,
    check_whole_multiple,
)
from dcjax.model.delay import TICK_TOL
from dcjax.model.dynamics import INTEGRATORS

DELAY_READS = ("exact", "interpolate")


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """Everything that sets a shape or the program (static, hashable).

    Attributes:
        duration: rollout length, s; a whole number of position-loop periods.
        dt: physics step, s; every loop period must be a whole number of steps.
        integrator: "rk4" (default, fourth order) or "semi_implicit_euler".
        dtype: "float32" (default, for throughput) or "float64".
        delay_read: "exact" (default: arrival at the consumer's next tick for Δ_f, sub-step
            switching of the motors for Δ_η) or "interpolate" (linear between taps).
        position_delay_capacity: ring-buffer slots for Δ_f, in position-loop samples; holds
            delays up to (capacity - 1)·(attitude ticks per position tick) - 1 attitude ticks.
        mixer_delay_capacity: ring-buffer slots for Δ_η, in mixer samples; holds delays up to
            (capacity - 1)·(physics steps per mixer tick) - 1 physics steps.
        divergence_bound: a rollout whose error exceeds this (m), or is non-finite, is diverged.
        unroll_inner: unroll the mixer-tick and physics-step scans (faster on CPU).
        checkpoint: rematerialise each position tick in reverse-mode gradients (jax.checkpoint),
            so memory holds one carry per position tick instead of every intermediate.
        flapping: fly the vehicles' flapping moment (Vehicle.flapping_moment). Off by default
            (the chapter's plant has none, and the term costs 13–18 % of the forward rate);
            `capacities_for` turns it on for plants that have one, and `check_delays` refuses
            such a plant without it.
    """

    duration: float = 10.0
    dt: float = 1e-3
    integrator: str = "rk4"
    dtype: str = "float32"
    delay_read: str = "exact"
    position_delay_capacity: int = 8
    mixer_delay_capacity: int = 8
    divergence_bound: float = 1.0
    unroll_inner: bool = True
    checkpoint: bool = False
    flapping: bool = False

    def __post_init__(self):
        for name in ("duration", "dt", "divergence_bound"):
            # stored as a plain float: the config is hashed as a static argument
            object.__setattr__(self, name, check_scalar(name, getattr(self, name)))
        check_positive("duration", self.duration, "s")
        check_positive("dt", self.dt, "s")
        check_choice("integrator", self.integrator, INTEGRATORS)
        check_choice("dtype", self.dtype, ("float32", "float64"))
        check_choice("delay_read", self.delay_read, DELAY_READS)
        for name in ("position_delay_capacity", "mixer_delay_capacity"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 2:
                raise DcjaxError(f"{name} must be an integer >= 2, got {value!r}")
        check_positive("divergence_bound", self.divergence_bound, "m")
        for name in ("unroll_inner", "checkpoint", "flapping"):
            if not isinstance(getattr(self, name), bool):
                raise DcjaxError(f"{name} must be True or False, got {getattr(self, name)!r}")

    @property
    def jnp_dtype(self):
        return jnp.dtype(self.dtype)


def check_precision(dtype: str) -> None:
    """A float64 request runs in float64 or fails here: JAX computes in float32 unless 64-bit
    mode is on (the CLI turns it on for float64 commands; from Python it is yours to turn on),
    and would otherwise cast every float64 value down with a warning, a silent wrong result."""
    if dtype == "float64" and not jax.config.jax_enable_x64:
        raise DcjaxError("float64 was asked for, but JAX runs in float32: turn 64-bit mode on "
                         "before the first computation, jax.config.update('jax_enable_x64', "
                         "True), or run inside `with jax.enable_x64(True):`")


@dataclasses.dataclass(frozen=True)
class LoopStructure:
    """The static shape of the nested scan and the loop periods (s) it implies.

    steps_per_mixer physics steps make a mixer (and rate-loop) tick, mixers_per_attitude of
    those an attitude tick, attitudes_per_position of those a position tick, and position_ticks
    of those the rollout.
    """

    dt: float
    steps_per_mixer: int
    mixers_per_attitude: int
    attitudes_per_position: int
    position_ticks: int

    @property
    def steps_per_attitude(self) -> int:
        return self.steps_per_mixer * self.mixers_per_attitude

    @property
    def steps_per_position(self) -> int:
        return self.steps_per_attitude * self.attitudes_per_position

    @property
    def n_steps(self) -> int:
        return self.steps_per_position * self.position_ticks

    @property
    def dt_mixer(self) -> float:
        return self.dt * self.steps_per_mixer

    @property
    def dt_attitude(self) -> float:
        return self.dt * self.steps_per_attitude

    @property
    def dt_position(self) -> float:
        return self.dt * self.steps_per_position


def loop_structure(vehicle, config: SimConfig) -> LoopStructure:
    """Whole-number loop ratios from the vehicle's rates and the physics step; refuses others."""
    t_mix, t_att, t_pos = 1.0 / vehicle.mixer_hz, 1.0 / vehicle.attitude_hz, 1.0 / vehicle.position_hz
    steps_per_mixer = check_whole_multiple("mixer period 1/mixer_hz", t_mix, config.dt, "dt")
    mixers = check_whole_multiple("attitude period 1/attitude_hz", t_att, t_mix,
                                  "the mixer period")
    attitudes = check_whole_multiple("position period 1/position_hz", t_pos, t_att,
                                     "the attitude period")
    ticks = check_whole_multiple("duration", config.duration, t_pos, "the position period")
    return LoopStructure(config.dt, steps_per_mixer, mixers, attitudes, ticks)


def max_delay_ticks(capacity: int, ticks_per_slot: int = 1) -> int:
    """The longest delay, in consumer ticks, that a buffer of `capacity` producer slots holds
    (a read may need the tap one consumer tick older than the delay)."""
    return (capacity - 1) * ticks_per_slot - 1


def delays_in_ticks(vehicle, loops: LoopStructure, config: SimConfig):
    """(Δ_f, Δ_η) in consumer ticks: attitude ticks for Δ_f, physics steps for Δ_η.

    The one seconds → ticks conversion of the delays, and the one function here that the traced
    loop calls (the delays are traced, so it is written in jnp). Each is clamped so that a traced
    value never reads past its buffer; the boundary (`check_delays`) refuses such values first,
    with a clear error.
    """
    ticks_f = jnp.clip(vehicle.position_delay / loops.dt_attitude, 0.0,
                       max_delay_ticks(config.position_delay_capacity,
                                       loops.attitudes_per_position))
    ticks_eta = jnp.clip(vehicle.mixer_delay / config.dt, 0.0,
                         max_delay_ticks(config.mixer_delay_capacity, loops.steps_per_mixer))
    return ticks_f, ticks_eta


def capacity_for_ticks(delay_ticks: float, ticks_per_slot: int) -> int:
    """The smallest capacity (producer slots) whose buffer holds `delay_ticks` consumer ticks."""
    whole = math.ceil(delay_ticks - TICK_TOL)
    return max(2, -(-(whole + 1) // ticks_per_slot) + 1)


@dataclasses.dataclass(frozen=True)
class DelayLine:
    """One of the two transport delays as the clock sees it (for checks and messages)."""

    name: str                 # the Vehicle field
    capacity_field: str       # the SimConfig field that sizes its buffer
    tick: float               # consumer tick, s
    ticks_per_slot: int       # consumer ticks per producer sample
    unit: str                 # what a consumer tick is called
    slot_name: str            # the producer loop, whose samples the buffer's slots hold


def delay_lines(vehicle, config: SimConfig) -> tuple[DelayLine, DelayLine]:
    """Δ_f (read by the attitude loop, stored per position tick) and Δ_η (read every physics
    step, stored per mixer tick)."""
    loops = loop_structure(vehicle, config)
    return (DelayLine("position_delay", "position_delay_capacity", loops.dt_attitude,
                      loops.attitudes_per_position, "attitude ticks", "position-loop"),
            DelayLine("mixer_delay", "mixer_delay_capacity", config.dt, loops.steps_per_mixer,
                      "physics steps", "mixer"))


def has_flapping_moment(vehicle) -> bool:
    """Whether the vehicle (possibly batched) has a non-zero flapping moment."""
    return bool(np.any(np.asarray(vehicle.flapping_moment) != 0))


def check_delays(vehicle, config: SimConfig) -> None:
    """Refuse plant delays that are negative, not finite, or beyond the ring buffers' capacity,
    and a flapping moment the config would not fly.

    Args:
        vehicle: a `Vehicle`, or a stacked batch of them.
        config: the `SimConfig` the vehicle would fly under.

    Returns:
        None; the check passed.

    Raises:
        DcjaxError: naming the delay, its value in s and in ticks, and the `SimConfig` field
            to raise (with the least capacity that holds it).
    """
    if has_flapping_moment(vehicle) and not config.flapping:
        moment = np.asarray(vehicle.flapping_moment, dtype=np.float64)
        raise DcjaxError(f"flapping_moment = {float(moment.flat[np.argmax(moment != 0)]):g} N m "
                         f"per m/s, but SimConfig.flapping is False, which would fly it without "
                         f"the moment: pass SimConfig(flapping=True)")
    for line in delay_lines(vehicle, config):
        arr = np.asarray(getattr(vehicle, line.name), dtype=np.float64)
        if not np.all(np.isfinite(arr)) or np.any(arr < 0):
            raise DcjaxError(f"{line.name} must be finite and >= 0 s, got {arr.tolist()}")
        cap = getattr(config, line.capacity_field)
        most = max_delay_ticks(cap, line.ticks_per_slot)
        worst = float(np.max(arr))
        if worst / line.tick > most + TICK_TOL:
            raise DcjaxError(
                f"{line.name} = {worst:g} s is {worst / line.tick:g} {line.unit}, beyond the ring "
                f"buffer (SimConfig.{line.capacity_field} = {cap} holds at most {most} "
                f"{line.unit} = {most * line.tick:g} s); raise {line.capacity_field} to at "
                f"least {capacity_for_ticks(worst / line.tick, line.ticks_per_slot)} (slots, "
                f"one per {line.slot_name} sample)")


def with_plant_terms(vehicle, config: SimConfig) -> SimConfig:
    """`config` with the optional plant terms on that the vehicle (possibly batched) has: the
    flapping moment when any flapping_moment is non-zero (it never turns a term off)."""
    if has_flapping_moment(vehicle) and not config.flapping:
        return dataclasses.replace(config, flapping=True)
    return config


def capacities_for(vehicle, config: SimConfig, position_delay: float,
                   mixer_delay: float) -> SimConfig:
    """`config` with ring buffers at least large enough for the given delays (s), and with the
    flapping moment on if the vehicle (possibly batched) has one (`with_plant_terms`)."""
    config = with_plant_terms(vehicle, config)
    changes = {}
    for line, delay in zip(delay_lines(vehicle, config), (position_delay, mixer_delay)):
        need = capacity_for_ticks(check_scalar(line.name, delay) / line.tick, line.ticks_per_slot)
        changes[line.capacity_field] = max(getattr(config, line.capacity_field), need)
    return dataclasses.replace(config, **changes)


def capacities_for_all(vehicles, config: SimConfig) -> SimConfig:
    """`config` with buffers for the longest delays of a (possibly batched) vehicle pytree, or
    of a list of vehicles (which may differ in loop rates)."""
    if isinstance(vehicles, (list, tuple)):
        for v in vehicles:
            config = capacities_for_all(v, config)
        return config
    return capacities_for(vehicles, config, float(np.max(np.asarray(vehicles.position_delay))),
                          float(np.max(np.asarray(vehicles.mixer_delay))))
