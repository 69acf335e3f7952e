"""The closed loop and the one place that owns time.

A rollout is a nested `jax.lax.scan` that mirrors the loop rates of seed Table 5.1: position
ticks → attitude ticks → mixer (and rate-loop) ticks → physics steps. Each loop is
sample-and-hold, so a slow loop computes only at its own rate. Within one instant the order is
position → attitude → mixer → physics. The two transport delays are ring buffers in the carry:
Δ_f on the attitude loop's input (in attitude ticks), Δ_η on the motors' input (in physics steps).

Tracking error is accumulated inside the scan (sampled after every physics step), so a batch
never stores traces; `rollout_trace` also returns the trace of a single rollout for plots.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from dcjax.attitude import AttitudeCommand, attitude_control
from dcjax.controllers import Controller
from dcjax.delay import (delay_line_prefill, delay_line_push, delay_line_read, max_delay_ticks,
                         split_delay)
from dcjax.dynamics import INTEGRATORS, RigidBodyState
from dcjax.errors import (DcjaxError, check_choice, check_positive, check_scalar,
                          check_whole_multiple)
from dcjax.flatness import flat_outputs
from dcjax.mixer import MixerState, mix
from dcjax.motors import motor_decay, motor_response
from dcjax.position import PositionState, position_control
from dcjax.rate import RateState, rate_control
from dcjax.rotation import matvec, rotation_to_quat
from dcjax.trajectory import Trajectory, evaluate, position
from dcjax.validation import validate_controller, validate_trajectory, validate_vehicle
from dcjax.vehicle import (GRAVITY, Vehicle, allocation_inverse, allocation_matrix,
                           max_rotor_thrust, wrench_from_thrusts)


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """Everything that sets a shape or the program (static, hashable).

    Attributes:
        duration: rollout length, s; a whole number of position-loop periods.
        dt: physics step, s; every loop period must be a whole number of steps.
        integrator: "rk4" (default, fourth order) or "semi_implicit_euler".
        dtype: "float32" (default, for throughput) or "float64".
        position_delay_capacity: ring-buffer slots for Δ_f, in position-loop samples; holds
            delays up to (capacity - 1)·(attitude ticks per position tick) - 1 attitude ticks.
        mixer_delay_capacity: ring-buffer slots for Δ_η, in mixer samples; holds delays up to
            (capacity - 1)·(physics steps per mixer tick) - 1 physics steps.
        divergence_bound: a rollout whose error exceeds this (m), or is non-finite, is diverged.
        unroll_inner: unroll the mixer-tick and physics-step scans (faster on CPU).
        checkpoint: rematerialise each position tick in reverse-mode gradients (jax.checkpoint),
            so memory holds one carry per position tick instead of every intermediate.
    """

    duration: float = 10.0
    dt: float = 1e-3
    integrator: str = "rk4"
    dtype: str = "float32"
    position_delay_capacity: int = 8
    mixer_delay_capacity: int = 8
    divergence_bound: float = 1.0
    unroll_inner: bool = True
    checkpoint: bool = False

    def __post_init__(self):
        for name in ("duration", "dt", "divergence_bound"):
            # stored as a plain float: the config is hashed as a static argument
            object.__setattr__(self, name, check_scalar(name, getattr(self, name)))
        check_positive("duration", self.duration, "s")
        check_positive("dt", self.dt, "s")
        check_choice("integrator", self.integrator, INTEGRATORS)
        check_choice("dtype", self.dtype, ("float32", "float64"))
        for name in ("position_delay_capacity", "mixer_delay_capacity"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 2:
                raise DcjaxError(f"{name} must be an integer >= 2, got {value!r}")
        check_positive("divergence_bound", self.divergence_bound, "m")

    @property
    def jnp_dtype(self):
        return jnp.dtype(self.dtype)


@dataclasses.dataclass(frozen=True)
class LoopStructure:
    """Physics steps per mixer tick, mixer ticks per attitude tick, attitude ticks per position
    tick and position ticks per rollout: the static shape of the nested scan."""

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


def loop_structure(vehicle: Vehicle, config: SimConfig) -> LoopStructure:
    """Whole-number loop ratios from the vehicle's rates and the physics step; refuses others."""
    t_mix, t_att, t_pos = 1.0 / vehicle.mixer_hz, 1.0 / vehicle.attitude_hz, 1.0 / vehicle.position_hz
    steps_per_mixer = check_whole_multiple("mixer period 1/mixer_hz", t_mix, config.dt, "dt")
    mixers = check_whole_multiple("attitude period 1/attitude_hz", t_att, t_mix,
                                  "the mixer period")
    attitudes = check_whole_multiple("position period 1/position_hz", t_pos, t_att,
                                     "the attitude period")
    ticks = check_whole_multiple("duration", config.duration, t_pos, "the position period")
    return LoopStructure(steps_per_mixer, mixers, attitudes, ticks)


@dataclasses.dataclass(frozen=True)
class Metrics:
    """Tracking metrics of one rollout (leaves gain a batch axis under vmap).

    rmse: sqrt(mean_t |p - p_d|²), m; max_err: max_t |p - p_d|, m; diverged: error non-finite or
    above the bound; diverged_at: first time it was, s (-1 when never).
    """

    rmse: jax.Array
    max_err: jax.Array
    diverged: jax.Array
    diverged_at: jax.Array


jax.tree_util.register_dataclass(
    Metrics, data_fields=["rmse", "max_err", "diverged", "diverged_at"], meta_fields=[]
)


@dataclasses.dataclass(frozen=True)
class Trace:
    """A single rollout sampled after every physics step: t (N,), pos, pos_d, vel (N, 3),
    quat (N, 4), eta (N, 4) rotor thrusts, u (N, 4) delayed rotor commands."""

    t: jax.Array
    pos: jax.Array
    pos_d: jax.Array
    vel: jax.Array
    quat: jax.Array
    eta: jax.Array
    u: jax.Array


jax.tree_util.register_dataclass(
    Trace, data_fields=["t", "pos", "pos_d", "vel", "quat", "eta", "u"], meta_fields=[]
)


@dataclasses.dataclass(frozen=True)
class Carry:
    """The whole scan carry: plant, loop memories, held outputs, delay lines, metrics, clock."""

    body: RigidBodyState
    eta: jax.Array
    position_state: PositionState
    rate_state: RateState
    mixer_state: MixerState
    command: AttitudeCommand     # attitude loop's held output
    force_line: jax.Array        # Δ_f ring buffer: position-loop packets (its held output)
    motor_line: jax.Array        # Δ_η ring buffer: mixer commands u (its held output)
    sum_sq: jax.Array
    max_sq: jax.Array
    diverged_at: jax.Array
    step: jax.Array              # physics step index (int32, unbatched)


jax.tree_util.register_dataclass(
    Carry, data_fields=[f.name for f in dataclasses.fields(Carry)], meta_fields=[]
)



def reference_force(vehicle: Vehicle, traj: Trajectory, t):
    """f̄ on the reference with zero error: m(p̈_d(t) - g), N."""
    acc = evaluate(traj, t).acc
    return vehicle.mass * (acc + jnp.zeros_like(acc).at[2].set(GRAVITY))


def reference_body_state(traj: Trajectory, t) -> RigidBodyState:
    """The rigid-body state exactly on the reference at time t (flatness gives q and ω)."""
    ref = evaluate(traj, t)
    r_d, omega_d, _, _ = flat_outputs(ref)
    return RigidBodyState(pos=ref.pos, vel=ref.vel, quat=rotation_to_quat(r_d), omega_b=omega_d)


def reference_rotor_thrusts(vehicle: Vehicle, traj: Trajectory, t):
    """η that produce the reference wrench (m|p̈_d - g|, J ω̇_d + ω_d × J ω_d) at time t, N."""
    _, omega, omega_dot, accel = flat_outputs(evaluate(traj, t))
    j = vehicle.inertia
    wrench = jnp.concatenate([(vehicle.mass * accel)[None],
                              j * omega_dot + jnp.cross(omega, j * omega)])
    return jnp.clip(matvec(allocation_inverse(vehicle), wrench), 0.0, max_rotor_thrust(vehicle))


def reference_packet(vehicle: Vehicle, ctrl: Controller, traj: Trajectory, t, dt_pos):
    """The position loop's output at time t had the vehicle always flown exactly on the reference
    (used to fill the delay line before t = 0, so a rollout has no start-up transient)."""
    f_now, f_prev = reference_force(vehicle, traj, t), reference_force(vehicle, traj, t - dt_pos)
    state = PositionState(integral=jnp.zeros_like(f_now), prev_force=f_prev,
                          force_rate=(f_now - f_prev) / dt_pos)
    packet, _ = position_control(vehicle, ctrl, evaluate(traj, t),
                                 reference_body_state(traj, t), state, dt_pos)
    return packet


def _cast(tree, dtype):
    return jax.tree.map(lambda x: jnp.asarray(x, dtype=dtype), tree)


@dataclasses.dataclass(frozen=True)
class Constants:
    """Per-rollout constants, computed once outside the scan."""

    alloc: jax.Array
    alloc_inv: jax.Array
    eta_max: jax.Array
    decays: tuple          # e^{-λ_η s} for s = 0, dt/2, dt (the RK4 stage times)
    delay_f: tuple         # Δ_f as (whole, fraction) attitude ticks
    delay_eta: tuple       # Δ_η as (whole, fraction) physics steps


jax.tree_util.register_dataclass(
    Constants, data_fields=[f.name for f in dataclasses.fields(Constants)], meta_fields=[])


def setup(vehicle: Vehicle, ctrl: Controller, traj: Trajectory, config: SimConfig):
    """Cast the inputs to the config's dtype and build the initial carry and the constants.

    The vehicle starts exactly on the reference (position, velocity, attitude and rates from
    flatness, rotors at the thrust it needs) and the delay lines hold the reference's past
    samples, so a rollout has no start-up transient.
    """
    dtype = config.jnp_dtype
    vehicle, ctrl, traj = _cast(vehicle, dtype), _cast(ctrl, dtype), _cast(traj, dtype)
    loops = loop_structure(vehicle, config)
    dt = config.dt
    dt_mix = dt * loops.steps_per_mixer
    dt_att = dt_mix * loops.mixers_per_attitude
    dt_pos = dt_att * loops.attitudes_per_position
    cap_f, cap_eta = config.position_delay_capacity, config.mixer_delay_capacity

    decay_half = motor_decay(vehicle.motor_gain, 0.5 * dt)   # e^{-λ_η dt/2}, RK4's mid-step
    # Delays in ticks of the consumer (attitude ticks for Δ_f, physics steps for Δ_η), clamped
    # so a traced value can never read past the buffer (the boundary `check_delays` refuses
    # such values with a clear error).
    max_f = max_delay_ticks(cap_f, loops.attitudes_per_position)
    max_eta = max_delay_ticks(cap_eta, loops.steps_per_mixer)
    consts = Constants(
        alloc=allocation_matrix(vehicle), alloc_inv=allocation_inverse(vehicle),
        eta_max=max_rotor_thrust(vehicle),
        decays=(jnp.ones_like(decay_half), decay_half, decay_half * decay_half),
        delay_f=split_delay(jnp.clip(vehicle.position_delay / dt_att, 0.0, max_f)),
        delay_eta=split_delay(jnp.clip(vehicle.mixer_delay / dt, 0.0, max_eta)))

    sample_times_f = -jnp.arange(cap_f).astype(dtype) * dt_pos
    history_f = jax.vmap(lambda t: reference_packet(vehicle, ctrl, traj, t, dt_pos))(
        sample_times_f)
    sample_times_eta = -jnp.arange(cap_eta).astype(dtype) * dt_mix
    history_eta = jax.vmap(lambda t: reference_rotor_thrusts(vehicle, traj, t))(sample_times_eta)
    zero = jnp.zeros((), dtype)
    body0 = reference_body_state(traj, zero)
    f0, f_prev = reference_force(vehicle, traj, zero), reference_force(vehicle, traj, -dt_pos)
    u0 = reference_rotor_thrusts(vehicle, traj, zero)
    wrench0 = matvec(consts.alloc, u0)
    carry = Carry(
        body=body0, eta=u0,
        position_state=PositionState(integral=jnp.zeros(3, dtype), prev_force=f_prev,
                                     force_rate=(f0 - f_prev) / dt_pos),
        rate_state=RateState(integral=jnp.zeros(3, dtype),
                             prev_err=(1.0 - ctrl.use_flatness) * body0.omega_b),
        mixer_state=MixerState(prev_torque=wrench0[1:], torque_rate=jnp.zeros(3, dtype)),
        command=attitude_control(history_f[0], body0),
        force_line=delay_line_prefill(history_f, cap_f),
        motor_line=delay_line_prefill(history_eta, cap_eta),
        sum_sq=zero, max_sq=zero, diverged_at=-jnp.ones((), dtype),
        step=jnp.zeros((), jnp.int32),
    )
    return (vehicle, ctrl, traj), carry, consts


def _simulate(vehicle: Vehicle, ctrl: Controller, traj: Trajectory, config: SimConfig,
              record: bool):
    (vehicle, ctrl, traj), carry, consts = setup(vehicle, ctrl, traj, config)
    dtype = config.jnp_dtype
    loops = loop_structure(vehicle, config)
    dt = config.dt
    dt_mix = dt * loops.steps_per_mixer
    dt_pos = dt_mix * loops.mixers_per_attitude * loops.attitudes_per_position
    alloc_inv, eta_max, decays = consts.alloc_inv, consts.eta_max, consts.decays
    delay_f, delay_eta = consts.delay_f, consts.delay_eta
    integrate = INTEGRATORS[config.integrator]
    bound_sq = config.divergence_bound**2

    def physics_step(c: Carry, _):
        u_delayed = delay_line_read(c.motor_line, c.step, delay_eta, loops.steps_per_mixer)

        def wrench_at(stage):
            w = wrench_from_thrusts(vehicle, motor_response(c.eta, u_delayed, decays[stage]))
            return w[0], w[1:]

        body = integrate(vehicle, c.body, wrench_at, dt)
        eta = motor_response(c.eta, u_delayed, decays[2])
        step = c.step + 1
        t = step.astype(dtype) * dt
        p_d = position(traj, t)
        sq = jnp.sum((body.pos - p_d) ** 2)
        bad = ~(sq <= bound_sq)        # also true for NaN
        diverged_at = jnp.where((c.diverged_at < 0) & bad, t, c.diverged_at)
        c = dataclasses.replace(c, body=body, eta=eta, sum_sq=c.sum_sq + sq,
                                max_sq=jnp.maximum(c.max_sq, sq), diverged_at=diverged_at,
                                step=step)
        out = (Trace(t=t, pos=body.pos, pos_d=p_d, vel=body.vel, quat=body.quat, eta=eta,
                     u=u_delayed) if record else None)
        return c, out

    def mixer_tick(c: Carry, _):
        torque, rate_state = rate_control(vehicle, ctrl, c.command, c.body.omega_b, c.rate_state,
                                          dt_mix)
        u, mixer_state = mix(ctrl, c.command, c.body.quat, torque, alloc_inv, eta_max,
                             c.mixer_state, dt_mix)
        line = delay_line_push(c.motor_line, c.step // loops.steps_per_mixer, u)
        c = dataclasses.replace(c, motor_line=line, rate_state=rate_state, mixer_state=mixer_state)
        return jax.lax.scan(physics_step, c, length=loops.steps_per_mixer,
                            unroll=config.unroll_inner)

    def attitude_tick(c: Carry, _):
        packet = delay_line_read(c.force_line, c.step // loops.steps_per_attitude, delay_f,
                                 loops.attitudes_per_position)
        c = dataclasses.replace(c, command=attitude_control(packet, c.body))
        return jax.lax.scan(mixer_tick, c, length=loops.mixers_per_attitude,
                            unroll=config.unroll_inner)

    def position_tick(c: Carry, _):
        t = c.step.astype(dtype) * dt
        packet, position_state = position_control(vehicle, ctrl, evaluate(traj, t), c.body,
                                                  c.position_state, dt_pos)
        line = delay_line_push(c.force_line, c.step // loops.steps_per_position, packet)
        c = dataclasses.replace(c, force_line=line, position_state=position_state)
        return jax.lax.scan(attitude_tick, c, length=loops.attitudes_per_position)

    body = jax.checkpoint(position_tick) if config.checkpoint else position_tick
    carry, trace = jax.lax.scan(body, carry, length=loops.position_ticks)
    rmse = jnp.sqrt(carry.sum_sq / loops.n_steps)
    metrics = Metrics(rmse=rmse, max_err=jnp.sqrt(carry.max_sq),
                      diverged=(carry.diverged_at >= 0) | ~jnp.isfinite(rmse),
                      diverged_at=carry.diverged_at)
    if record:
        trace = jax.tree.map(lambda x: x.reshape((loops.n_steps,) + x.shape[4:]), trace)
    return metrics, trace


def rollout(vehicle: Vehicle, ctrl: Controller, traj: Trajectory,
            config: SimConfig = SimConfig()) -> Metrics:
    """Fly one rollout and return its tracking metrics (pure; jit/vmap/grad it freely).

    Args:
        vehicle: the plant, including its true delays (a `Vehicle` pytree).
        ctrl: controller gains, switches and compensator estimates (a `Controller` pytree).
        traj: the reference (a `Trajectory` pytree).
        config: static settings (a hashable `SimConfig`).
    """
    return _simulate(vehicle, ctrl, traj, config, record=False)[0]


def rollout_trace(vehicle: Vehicle, ctrl: Controller, traj: Trajectory,
                  config: SimConfig = SimConfig()) -> tuple[Metrics, Trace]:
    """Like `rollout`, also returning the trace sampled after every physics step."""
    return _simulate(vehicle, ctrl, traj, config, record=True)


def check_delays(vehicle: Vehicle, config: SimConfig) -> None:
    """Refuse plant delays (possibly batched) that do not fit the ring buffers' capacity."""
    loops = loop_structure(vehicle, config)
    dt_att = config.dt * loops.steps_per_attitude
    checks = (("position_delay", vehicle.position_delay, dt_att,
               max_delay_ticks(config.position_delay_capacity, loops.attitudes_per_position),
               "position_delay_capacity", config.position_delay_capacity, "attitude ticks"),
              ("mixer_delay", vehicle.mixer_delay, config.dt,
               max_delay_ticks(config.mixer_delay_capacity, loops.steps_per_mixer),
               "mixer_delay_capacity", config.mixer_delay_capacity, "physics steps"))
    for name, value, tick, most, cap_name, cap, unit in checks:
        arr = np.asarray(value, dtype=np.float64)
        if not np.all(np.isfinite(arr)) or np.any(arr < 0):
            raise DcjaxError(f"{name} must be finite and >= 0 s, got {arr.tolist()}")
        worst = float(np.max(arr))
        if worst / tick > most + 1e-6:
            raise DcjaxError(
                f"{name} = {worst:g} s is {worst / tick:g} {unit}, beyond the ring buffer "
                f"(SimConfig.{cap_name} = {cap} holds at most {most} {unit} = "
                f"{most * tick:g} s); raise {cap_name}")


def capacities_for(vehicle: Vehicle, config: SimConfig, position_delay: float,
                   mixer_delay: float) -> SimConfig:
    """`config` with ring buffers at least large enough for the given delays (s)."""
    loops = loop_structure(vehicle, config)
    dt_att = config.dt * loops.steps_per_attitude
    need_f = int(np.ceil(position_delay / dt_att - 1e-6))
    need_eta = int(np.ceil(mixer_delay / config.dt - 1e-6))
    cap_f = -(-(need_f + 1) // loops.attitudes_per_position) + 1
    cap_eta = -(-(need_eta + 1) // loops.steps_per_mixer) + 1
    return dataclasses.replace(
        config, position_delay_capacity=max(config.position_delay_capacity, cap_f),
        mixer_delay_capacity=max(config.mixer_delay_capacity, cap_eta))


@functools.partial(jax.jit, static_argnames=("config",))
def _batch(vehicles, ctrls, trajs, config):
    return jax.vmap(rollout, in_axes=(0, 0, 0, None))(vehicles, ctrls, trajs, config)


def rollout_batch(vehicles: Vehicle, ctrls: Controller, trajs: Trajectory,
                  config: SimConfig = SimConfig()) -> Metrics:
    """Many rollouts in one compiled call: every leaf carries a leading batch axis (see `stack`).

    Changing any leaf's values never recompiles; only a new batch size or static structure does.
    """
    validate_vehicle(vehicles)
    validate_controller(ctrls)
    validate_trajectory(trajs)
    check_delays(vehicles, config)
    return _batch(vehicles, ctrls, trajs, config)


def stack(items):
    """Stack a list of same-structure pytrees along a new leading batch axis."""
    return jax.tree.map(lambda *xs: jnp.stack(xs), *items)
