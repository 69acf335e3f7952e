"""The closed loop and the one place that owns time.

A rollout is a nested `jax.lax.scan` that mirrors the loop rates of O'Connell 2023, Table 5.1:
position ticks → attitude ticks → mixer (and rate-loop) ticks → physics steps. Each loop is
sample-and-hold, so a slow loop computes only at its own rate. Within one instant the order is
position → attitude → mixer → physics. The two transport delays are ring buffers in the carry:
Δ_f on the attitude loop's input (in attitude ticks), Δ_η on the motors' input (in physics steps).

Tracking error is accumulated inside the scan (sampled after every physics step), so a batch
never stores traces; `rollout_trace` also returns the trace of a single rollout for plots.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from dcjax.model.attitude import AttitudeCommand, attitude_control
from dcjax.model.controllers import Controller
from dcjax.model.crazyflie_mellinger import CrazyflieMellinger, mellinger_step
from dcjax.model.crazyflie_mellinger import initial_state as mellinger_initial_state
from dcjax.model.crazyflie_pid import (
    DEG,
    CrazyfliePid,
    attitude_rates,
    battery_compensated,
    euler_degrees,
    hover_counts,
    initial_position_state,
    legacy_mix,
    pid_zero,
    position_velocity,
    power_cap,
    power_distribution,
    pwm_rotor_thrusts,
    rate_torques,
)
from dcjax.model.delay import (
    arrival_read,
    arrival_ticks,
    delay_line_prefill,
    delay_line_push,
    delay_line_read,
    split_delay,
)
from dcjax.model.dynamics import INTEGRATORS, RigidBodyState
from dcjax.model.firmware_leads import led_counts, led_measurement, steady_mixer_lead
from dcjax.model.flatness import flat_outputs
from dcjax.model.mixer import MixerState, mix
from dcjax.model.motors import switch_decays, switched_motor_response
from dcjax.model.position import PositionState, position_control
from dcjax.model.rate import RateState, rate_control
from dcjax.model.rotation import matvec, rotation_to_quat
from dcjax.model.trajectory import (
    SetpointTrack,
    Trajectory,
    evaluate,
    held_index,
    position,
)
from dcjax.model.vehicle import (
    GRAVITY,
    Vehicle,
    allocation_inverse,
    allocation_matrix,
    max_rotor_thrust,
    wrench_from_thrusts,
)
from dcjax.sim.clock import SimConfig, delays_in_ticks, loop_structure


@dataclasses.dataclass(frozen=True)
class Metrics:
    """Tracking metrics of one rollout (leaves gain a batch axis under vmap).

    Attributes:
        rmse: sqrt(mean_t |p - p_d|²), m.
        max_err: max_t |p - p_d|, m.
        diverged: whether the error became non-finite or exceeded `SimConfig.divergence_bound`.
        diverged_at: the first time it did, s (-1 when never).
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
    """A single rollout sampled after every physics step (N steps).

    Attributes:
        t: time, s, (N,).
        pos: position, m, world frame, (N, 3).
        pos_d: the reference position p_d(t), m, (N, 3).
        vel: velocity, m/s, world frame, (N, 3).
        quat: attitude quaternion, scalar-first, body → world, (N, 4).
        omega_b: body rates, rad/s, (N, 3).
        eta: rotor thrusts, N, (N, 4).
        u: the rotor commands after the mixer delay Δ_η, N, (N, 4).
        command: the mixer's output before Δ_η (what a flight log records), N, (N, 4).
    """

    t: jax.Array
    pos: jax.Array
    pos_d: jax.Array
    vel: jax.Array
    quat: jax.Array
    omega_b: jax.Array
    eta: jax.Array
    u: jax.Array
    command: jax.Array


jax.tree_util.register_dataclass(
    Trace, data_fields=["t", "pos", "pos_d", "vel", "quat", "omega_b", "eta", "u", "command"],
    meta_fields=[]
)


@dataclasses.dataclass(frozen=True)
class Carry:
    """The whole scan carry: plant, loop memories, held outputs, delay lines, metrics, clock."""

    body: RigidBodyState
    eta: jax.Array
    position_state: PositionState
    rate_state: RateState
    mixer_state: MixerState
    attitude_state: tuple        # the attitude loop's memory (the firmware's PIDs; () otherwise)
    command: AttitudeCommand     # attitude loop's held output
    force_line: jax.Array        # Δ_f ring buffer: position-loop packets (its held output)
    motor_line: jax.Array        # Δ_η ring buffer: mixer commands u (its held output)
    motor_command: jax.Array     # u′, the delayed command in effect at the end of the last step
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
    decays: tuple          # motors' switch_decays at s = 0, dt/2, dt (the RK4 stage times)
    delay_f: tuple         # Δ_f as the (whole, fraction) attitude ticks the read uses
    delay_eta: tuple       # Δ_η read of the command in effect after a step's switch, steps
    ticks_f: jax.Array     # Δ_f in attitude ticks (the exact read's derivative needs it whole)


jax.tree_util.register_dataclass(
    Constants, data_fields=[f.name for f in dataclasses.fields(Constants)], meta_fields=[])


def _constants(vehicle: Vehicle, config: SimConfig, loops) -> Constants:
    """The delays as the reads use them, the allocation, the rotor limit and the motor decays."""
    dt = config.dt
    ticks_f, ticks_eta = delays_in_ticks(vehicle, loops, config)
    if config.delay_read == "exact":
        # Δ_f: the attitude loop samples, so a packet counts from its first tick after arrival.
        # Δ_η: at step n the command sent n - Δ_η/dt steps ago arrives σ = frac·dt into the
        # step; before it the previous command (one whole step further back) is in effect.
        # σ = 0 (whole ticks) gives the held case exactly, and σ stays differentiable.
        delay_f = arrival_ticks(ticks_f)
        whole, frac = split_delay(ticks_eta)
        delay_eta = (whole, jnp.zeros_like(frac))
        switch_at = frac * dt
    else:
        delay_f = split_delay(ticks_f)
        delay_eta = split_delay(ticks_eta)
        switch_at = jnp.zeros_like(ticks_eta)
    return Constants(
        alloc=allocation_matrix(vehicle), alloc_inv=allocation_inverse(vehicle),
        eta_max=max_rotor_thrust(vehicle),
        decays=tuple(switch_decays(vehicle.motor_gain, s, switch_at) for s in (0.0, 0.5 * dt, dt)),
        delay_f=delay_f, delay_eta=delay_eta, ticks_f=ticks_f)


def _initial_carry(config: SimConfig, loops, consts: Constants, body0, u0, history_f,
                   history_eta, position_state, rate_state, mixer_state, attitude_state,
                   command) -> Carry:
    """The carry at t = 0 from a law's initial states and its delay lines' past samples."""
    dtype = config.jnp_dtype
    motor_line = delay_line_prefill(history_eta, config.mixer_delay_capacity)
    zero = jnp.zeros((), dtype)
    return Carry(
        body=body0, eta=u0, position_state=position_state, rate_state=rate_state,
        mixer_state=mixer_state, attitude_state=attitude_state, command=command,
        force_line=delay_line_prefill(history_f, config.position_delay_capacity),
        motor_line=motor_line,
        # in effect just before t = 0: the command one whole step older than the first read
        motor_command=delay_line_read(motor_line, 0, (consts.delay_eta[0] + 1,
                                                      consts.delay_eta[1]),
                                      loops.steps_per_mixer),
        sum_sq=zero, max_sq=zero, diverged_at=-jnp.ones((), dtype),
        step=jnp.zeros((), jnp.int32),
    )


def setup(vehicle: Vehicle, ctrl, traj: Trajectory, config: SimConfig):
    """Cast the inputs to the config's dtype and build the initial carry and the constants.

    The vehicle starts exactly on the reference (position, velocity, attitude and rates from
    flatness, rotors at the thrust it needs) and the delay lines hold the reference's past
    samples, so a rollout has no start-up transient. ctrl: a chapter `Controller` or one of the
    firmware's controllers, `CrazyfliePid` or `CrazyflieMellinger` (their start:
    `firmware_setup`).
    """
    dtype = config.jnp_dtype
    vehicle, ctrl, traj = _cast(vehicle, dtype), _cast(ctrl, dtype), _cast(traj, dtype)
    loops = loop_structure(vehicle, config)
    consts = _constants(vehicle, config, loops)
    if isinstance(ctrl, FIRMWARE_CONTROLLERS):
        return (vehicle, ctrl, traj), firmware_setup(vehicle, ctrl, traj, config, loops,
                                                     consts), consts
    dt_mix, dt_pos = loops.dt_mixer, loops.dt_position
    sample_times_f = -jnp.arange(config.position_delay_capacity).astype(dtype) * dt_pos
    history_f = jax.vmap(lambda t: reference_packet(vehicle, ctrl, traj, t, dt_pos))(
        sample_times_f)
    sample_times_eta = -jnp.arange(config.mixer_delay_capacity).astype(dtype) * dt_mix
    history_eta = jax.vmap(lambda t: reference_rotor_thrusts(vehicle, traj, t))(sample_times_eta)
    zero = jnp.zeros((), dtype)
    body0 = reference_body_state(traj, zero)
    f0, f_prev = reference_force(vehicle, traj, zero), reference_force(vehicle, traj, -dt_pos)
    u0 = reference_rotor_thrusts(vehicle, traj, zero)
    wrench0 = matvec(consts.alloc, u0)
    carry = _initial_carry(
        config, loops, consts, body0, u0, history_f, history_eta,
        position_state=PositionState(integral=jnp.zeros(3, dtype), prev_force=f_prev,
                                     force_rate=(f0 - f_prev) / dt_pos),
        rate_state=RateState(integral=jnp.zeros(3, dtype),
                             prev_err=(1.0 - ctrl.use_flatness) * body0.omega_b),
        mixer_state=MixerState(prev_torque=wrench0[1:], torque_rate=jnp.zeros(3, dtype)),
        attitude_state=(), command=attitude_control(history_f[0], body0))
    return (vehicle, ctrl, traj), carry, consts


# ---- the two laws: what each loop computes, by controller ----------------------------------------
# Every loop rate, delay line, motor and physics step is shared; a law says what the position,
# attitude and mixer ticks compute and hold.

class ChapterLaw:
    """The five controllers of the chapter (Table 5.2): one law with switches."""

    @staticmethod
    def position(vehicle, ctrl, traj, t, body, state, dt_pos):
        return position_control(vehicle, ctrl, evaluate(traj, t), body, state, dt_pos)

    @staticmethod
    def attitude(ctrl, packet, body, state, dt_att):
        return attitude_control(packet, body), state

    @staticmethod
    def mixer(vehicle, ctrl, command, body, rate_state, mixer_state, consts, dt_mix):
        torque, rate_state = rate_control(vehicle, ctrl, command, body.omega_b, rate_state,
                                          dt_mix)
        u, mixer_state = mix(ctrl, command, body.quat, torque, consts.alloc_inv, consts.eta_max,
                             mixer_state, dt_mix)
        return u, rate_state, mixer_state


def observed_position_velocity(traj, t, body: RigidBodyState):
    """The position and velocity the firmware's position loop sees at t: a `SetpointTrack`'s
    logged estimate error added to the state (the vehicle flew on its estimate)."""
    if not isinstance(traj, SetpointTrack):
        return body.pos, body.vel
    error = traj.estimate_error[held_index(traj, t)]
    return body.pos + error[:3], body.vel + error[3:]


def led_observation(ctrl, traj, t, body: RigidBodyState, prev_vel, dt_pos):
    """What a firmware position loop reads: the observed position and velocity, predicted
    forward by its position lead (`firmware_leads.led_measurement`; unchanged at 0), and the
    observed velocity (the lead's memory for the next tick)."""
    pos, vel = observed_position_velocity(traj, t, body)
    led_pos, led_vel = led_measurement(pos, vel, prev_vel, ctrl.position_lead, dt_pos)
    return led_pos, led_vel, vel


def firmware_motors(vehicle, ctrl, thrust, torques, lead_state, consts, dt_mix):
    """The firmware's power distribution with its mixer lead on the thrust requests
    (`firmware_leads.led_counts`; unchanged at 0) and the plant's rotor thrusts of the PWM."""
    counts, lead_state = led_counts(legacy_mix(thrust, torques), lead_state, ctrl.mixer_lead,
                                    ctrl.mixer_lead_tau, dt_mix)
    pwm = power_cap(battery_compensated(ctrl, counts))
    return jnp.clip(pwm_rotor_thrusts(vehicle, ctrl, pwm), 0.0, consts.eta_max), lead_state


class FirmwareLaw:
    """The Crazyflie firmware's PID cascade (`dcjax.model.crazyflie_pid`).

    packet (position → attitude, through Δ_f): roll°, legacy pitch°, thrust counts, yaw_d°;
    command (attitude → rate loop): desired rates (deg/s, legacy pitch) and thrust counts.
    Position state: the loop's PIDs and the velocity it read last (its position lead's
    memory); mixer state: the mixer lead's (`firmware_leads.MixerLeadState`)."""

    @staticmethod
    def position(vehicle, ctrl, traj, t, body, state, dt_pos):
        ref = evaluate(traj, t)
        loop_state, prev_vel = state
        pos, vel, seen = led_observation(ctrl, traj, t, body, prev_vel, dt_pos)
        out, loop_state = position_velocity(ctrl, ref.pos, pos, vel,
                                            euler_degrees(body.quat)[2], loop_state,
                                            1.0 / dt_pos)
        return jnp.concatenate([out, (ref.yaw * DEG)[None]]), (loop_state, seen)

    @staticmethod
    def attitude(ctrl, packet, body, state, dt_att):
        attitude_d = jnp.stack([packet[0], packet[1], packet[3]])
        rates_d, state = attitude_rates(ctrl, attitude_d, body.quat, state, 1.0 / dt_att)
        return jnp.concatenate([rates_d, packet[2:3]]), state

    @staticmethod
    def mixer(vehicle, ctrl, command, body, rate_state, mixer_state, consts, dt_mix):
        torques, rate_state = rate_torques(ctrl, command[:3], body.omega_b, rate_state,
                                           1.0 / dt_mix)
        u, mixer_state = firmware_motors(vehicle, ctrl, command[3], torques, mixer_state,
                                         consts, dt_mix)
        return u, rate_state, mixer_state


class MellingerLaw:
    """The Crazyflie firmware's Mellinger controller (`dcjax.model.crazyflie_mellinger`), whole
    at the attitude rate (500 Hz) as the firmware runs it.

    packet (position tick → attitude tick, through Δ_f): what the controller reads of the
    setpoint and the estimate, sampled at the position rate (the onboard estimate of position
    and velocity moves at about that rate): setpoint position, velocity, acceleration (m, m/s,
    m/s², world), the estimate's position and velocity, and yaw_d°; command (attitude tick →
    mixer): thrust counts and the (roll, pitch, yaw) commands, counts. Position state: the
    velocity read last (the position lead's memory); mixer state: the mixer lead's."""

    @staticmethod
    def position(vehicle, ctrl, traj, t, body, state, dt_pos):
        ref = evaluate(traj, t)
        pos, vel, seen = led_observation(ctrl, traj, t, body, state, dt_pos)
        packet = jnp.concatenate([ref.pos, ref.vel, ref.acc, pos, vel, (ref.yaw * DEG)[None]])
        return packet, seen

    @staticmethod
    def attitude(ctrl, packet, body, state, dt_att):
        thrust, torques, state = mellinger_step(
            ctrl, packet[0:3], packet[15], packet[9:12], packet[12:15], body.quat, body.omega_b,
            state, dt_att, setpoint_vel=packet[3:6], setpoint_acc=packet[6:9])
        return jnp.concatenate([thrust[None], torques]), state

    @staticmethod
    def mixer(vehicle, ctrl, command, body, rate_state, mixer_state, consts, dt_mix):
        u, mixer_state = firmware_motors(vehicle, ctrl, command[0], command[1:], mixer_state,
                                         consts, dt_mix)
        return u, rate_state, mixer_state


FIRMWARE_CONTROLLERS = (CrazyfliePid, CrazyflieMellinger)


def law_of(ctrl):
    """What each loop tick computes for this controller (the same loops, delays and plant)."""
    if isinstance(ctrl, CrazyflieMellinger):
        return MellingerLaw
    return FirmwareLaw if isinstance(ctrl, CrazyfliePid) else ChapterLaw


def firmware_setup(vehicle: Vehicle, ctrl, traj: Trajectory, config: SimConfig,
                   loops, consts: Constants) -> Carry:
    """A firmware controller's start: on the reference, as the chapter's (a `SetpointTrack` at
    its logged start state, its position integrators as the log held them), the motors at the
    thrust counts that hover the plant. The PID cascade: level packets at those counts, the
    z-velocity integrator already holding them above thrustBase, as in a steady flight, every
    other integrator at 0. The Mellinger controller: packets of the start, its z integral
    holding the hover thrust as far as its clamp allows (`crazyflie_mellinger.initial_state`)."""
    dtype = config.jnp_dtype
    zero = jnp.zeros((), dtype)
    position_integral = None
    if isinstance(traj, SetpointTrack):         # a replayed flight starts where it was
        body0 = RigidBodyState(pos=traj.start_pos, vel=traj.start_vel, quat=traj.start_quat,
                               omega_b=traj.start_omega)
        position_integral = traj.start_position_integral
    else:
        body0 = reference_body_state(traj, zero)
    hover = hover_counts(vehicle, ctrl)
    times_f = -jnp.arange(config.position_delay_capacity).astype(dtype) * loops.dt_position
    u0 = pwm_rotor_thrusts(vehicle, ctrl, power_distribution(ctrl, hover, jnp.zeros(3, dtype)))
    hover_mix = legacy_mix(hover, jnp.zeros(3, dtype))
    # the position lead's last velocity: the velocity the loop sees at the start
    vel0 = observed_position_velocity(traj, zero, body0)[1]
    history_eta = jnp.tile(u0, (config.mixer_delay_capacity, 1))
    if isinstance(ctrl, CrazyflieMellinger):
        past_body = ((lambda t: body0) if isinstance(traj, SetpointTrack)
                     else (lambda t: reference_body_state(traj, t)))
        history_f = jax.vmap(lambda t: MellingerLaw.position(
            vehicle, ctrl, traj, t, past_body(t), past_body(t).vel, loops.dt_position)[0])(
                times_f)
        return _initial_carry(
            config, loops, consts, body0, u0, history_f, history_eta, position_state=vel0,
            rate_state=(), mixer_state=steady_mixer_lead(hover_mix),
            attitude_state=mellinger_initial_state(ctrl, hover, position_integral,
                                                   body0.omega_b),
            command=jnp.stack([hover, zero, zero, zero]))
    yaw_at = lambda t: evaluate(traj, t).yaw * DEG  # noqa: E731
    history_f = jax.vmap(lambda t: jnp.stack([zero, zero, hover, yaw_at(t)]))(times_f)
    return _initial_carry(
        config, loops, consts, body0, u0, history_f, history_eta,
        position_state=(initial_position_state(ctrl, hover, position_integral), vel0),
        rate_state=pid_zero(3, dtype), mixer_state=steady_mixer_lead(hover_mix),
        attitude_state=pid_zero(3, dtype),
        command=jnp.stack([zero, zero, zero, hover]))


def _simulate(vehicle: Vehicle, ctrl, traj: Trajectory, config: SimConfig,
              record: bool, excitation=None):
    (vehicle, ctrl, traj), carry, consts = setup(vehicle, ctrl, traj, config)
    law = law_of(ctrl)
    dtype = config.jnp_dtype
    loops = loop_structure(vehicle, config)
    dt, dt_mix, dt_pos = config.dt, loops.dt_mixer, loops.dt_position
    decays = consts.decays
    integrate = INTEGRATORS[config.integrator]
    bound_sq = config.divergence_bound**2

    def physics_step(c: Carry, _):
        # The command in effect at this step's start is the one in effect at the last step's
        # end (carried, so one read per step); it matters only when a switch falls inside.
        u_start = c.motor_command
        u_delayed = delay_line_read(c.motor_line, c.step, consts.delay_eta,
                                    loops.steps_per_mixer)
        # the mixer's command held over this step, before Δ_η (recorded only)
        sent = (delay_line_read(c.motor_line, c.step, (0, jnp.zeros((), dtype)),
                                loops.steps_per_mixer) if record is True else None)

        def wrench_at(stage):
            eta = switched_motor_response(c.eta, u_start, u_delayed, decays[stage])
            w = wrench_from_thrusts(vehicle, eta)
            return w[0], w[1:]

        body = integrate(vehicle, c.body, wrench_at, dt, config.flapping)
        eta = switched_motor_response(c.eta, u_start, u_delayed, decays[2])
        step = c.step + 1
        t = step.astype(dtype) * dt
        p_d = position(traj, t)
        sq = jnp.sum((body.pos - p_d) ** 2)
        if isinstance(traj, SetpointTrack):      # a replayed flight ends at its stop
            sq = jnp.where(t <= traj.stop + 0.5 * dt, sq, 0.0)
        bad = ~(sq <= bound_sq)        # also true for NaN
        diverged_at = jnp.where((c.diverged_at < 0) & bad, t, c.diverged_at)
        c = dataclasses.replace(c, body=body, eta=eta, motor_command=u_delayed,
                                sum_sq=c.sum_sq + sq,
                                max_sq=jnp.maximum(c.max_sq, sq), diverged_at=diverged_at,
                                step=step)
        if record == "positions":
            out = body.pos
        elif record:
            out = Trace(t=t, pos=body.pos, pos_d=p_d, vel=body.vel, quat=body.quat,
                        omega_b=body.omega_b, eta=eta, u=u_delayed, command=sent)
        else:
            out = None
        return c, out

    def mixer_tick(c: Carry, _):
        u, rate_state, mixer_state = law.mixer(vehicle, ctrl, c.command, c.body, c.rate_state,
                                               c.mixer_state, consts, dt_mix)
        if excitation is not None:
            u = jnp.clip(u + excitation[c.step // loops.steps_per_mixer], 0.0, consts.eta_max)
        line = delay_line_push(c.motor_line, c.step // loops.steps_per_mixer, u)
        c = dataclasses.replace(c, motor_line=line, rate_state=rate_state, mixer_state=mixer_state)
        return jax.lax.scan(physics_step, c, length=loops.steps_per_mixer,
                            unroll=config.unroll_inner)

    def attitude_tick(c: Carry, _):
        tick = c.step // loops.steps_per_attitude
        if config.delay_read == "exact":    # exact, with the interpolating read's slope in Δ_f
            packet = arrival_read(c.force_line, tick, consts.ticks_f,
                                  loops.attitudes_per_position)
        else:
            packet = delay_line_read(c.force_line, tick, consts.delay_f,
                                     loops.attitudes_per_position)
        command, attitude_state = law.attitude(ctrl, packet, c.body, c.attitude_state,
                                               loops.dt_attitude)
        c = dataclasses.replace(c, command=command, attitude_state=attitude_state)
        return jax.lax.scan(mixer_tick, c, length=loops.mixers_per_attitude,
                            unroll=config.unroll_inner)

    def position_tick(c: Carry, _):
        t = c.step.astype(dtype) * dt
        packet, position_state = law.position(vehicle, ctrl, traj, t, c.body, c.position_state,
                                              dt_pos)
        line = delay_line_push(c.force_line, c.step // loops.steps_per_position, packet)
        c = dataclasses.replace(c, force_line=line, position_state=position_state)
        return jax.lax.scan(attitude_tick, c, length=loops.attitudes_per_position)

    body = jax.checkpoint(position_tick) if config.checkpoint else position_tick
    carry, trace = jax.lax.scan(body, carry, length=loops.position_ticks)
    counted = loops.n_steps
    if isinstance(traj, SetpointTrack):
        counted = jnp.clip(jnp.floor(traj.stop / dt + 0.5), 1, loops.n_steps)
    rmse = jnp.sqrt(carry.sum_sq / counted)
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

    Returns:
        `Metrics` of JAX scalars (arrays with the batch axes under vmap). Nothing is
        validated here: `simulate` checks the inputs first, `check_delays` the delays.
    """
    return _simulate(vehicle, ctrl, traj, config, record=False)[0]


def rollout_trace(vehicle: Vehicle, ctrl: Controller, traj: Trajectory,
                  config: SimConfig = SimConfig(), excitation=None) -> tuple[Metrics, Trace]:
    """Like `rollout`, also returning the trace sampled after every physics step.

    Args:
        vehicle: the plant, including its true delays (a `Vehicle` pytree).
        ctrl: controller gains, switches and compensator estimates.
        traj: the reference (a `Trajectory` pytree).
        config: static settings (a hashable `SimConfig`).
        excitation: optional (mixer ticks, 4) rotor thrusts (N) added to the mixer's output
            before its clip, as a system-identification flight injects a test signal
            (`dcjax.sysid.synthetic`).

    Returns:
        (`Metrics`, `Trace`), JAX arrays; the trace has one row per physics step.
    """
    return _simulate(vehicle, ctrl, traj, config, record=True, excitation=excitation)


def rollout_positions(vehicle: Vehicle, ctrl, traj: Trajectory,
                      config: SimConfig = SimConfig()):
    """Like `rollout`, also returning the position after every physics step, (steps, 3): the
    one trace a tracking error needs, small enough to batch and differentiate."""
    return _simulate(vehicle, ctrl, traj, config, record="positions")


def stack(items):
    """Stack same-structure pytrees along a new leading batch axis.

    Args:
        items: a sequence of pytrees (vehicles, controllers, trajectories) whose leaves have
            equal shapes and whose static fields (a vehicle's name and loop rates, a
            trajectory's kind) agree.

    Returns:
        One pytree of the same structure whose every leaf has a leading axis of len(items).

    Raises:
        DcjaxError: for an empty sequence, items of different kinds or static fields (a batch
            shares one compiled program, so vehicles of different loop rates fly in separate
            batches), or leaves of different shapes.
    """
    from dcjax.errors import DcjaxError

    items = list(items)
    if not items:
        raise DcjaxError("stack needs at least one item, got an empty sequence")
    first = jax.tree_util.tree_structure(items[0])
    for k, item in enumerate(items[1:], start=1):
        other = jax.tree_util.tree_structure(item)
        if other != first:
            raise DcjaxError(
                f"stack: item {k} differs from item 0 in its kind or static fields "
                f"({_static_fields(item)} against {_static_fields(items[0])}); a batch shares one "
                f"compiled program, so fly such items in separate batches")
        shapes = [(jnp.shape(a), jnp.shape(b)) for a, b in
                  zip(jax.tree.leaves(items[0]), jax.tree.leaves(item))]
        if any(a != b for a, b in shapes):
            a, b = next((a, b) for a, b in shapes if a != b)
            raise DcjaxError(f"stack: item {k} has a leaf of shape {b} where item 0 has {a}")
    return jax.tree.map(lambda *xs: jnp.stack(xs), *items)


def _static_fields(item) -> str:
    """A pytree dataclass's static fields (plain Python strings and numbers, where its leaves
    are arrays) as `Type(name=value, ...)`."""
    if not dataclasses.is_dataclass(item):
        return type(item).__name__
    static = [f"{f.name}={getattr(item, f.name)!r}" for f in dataclasses.fields(item)
              if isinstance(getattr(item, f.name), (str, int, float))
              and not isinstance(getattr(item, f.name), bool)]
    return f"{type(item).__name__}({', '.join(static)})"
