"""The Crazyflie firmware's default PID cascade, in dcjax's closed loop (docs/model.md §4b).

The firmware (bitcraze/crazyflie-firmware, GPL-3; read for its facts, not copied) flies
position → velocity → attitude → rate → power distribution, in its own units: metres and m/s,
degrees and deg/s, thrust and torque in 16-bit counts. What each stage does, and the file it is
read from:

- `pid_update` — one PID (src/modules/src/pid.c): error = desired − measured (wrapped into
  ±180° for yaw), P + I + D with the integral clamped to ±iLimit, the derivative a backward
  difference optionally low-passed (lpf2p, the 2nd-order Butterworth of `dcjax.model.pwm`),
  the output clamped to ±outputLimit (0: unclamped).
- `position_velocity` — the position loop at 100 Hz (position_controller_pid.c): in the
  body-yaw frame, position PIDs give a velocity setpoint capped at ±1.1·xVelMax (no velocity
  feed-forward from an absolute-position setpoint); velocity PIDs give roll and pitch in degrees
  (capped at ±1.1·rLimit, then ±rLimit) and the thrust counts 1000·out + thrustBase, at least
  thrustMin, in [0, 65535].
- `attitude_rates` — the attitude PIDs at 500 Hz (attitude_pid_controller.c): roll, pitch,
  yaw in degrees → desired body rates in deg/s. The firmware's pitch is inverted ("legacy CF2
  body coordinate system", stabilizer_types.h), and so is its pitch rate (−gyro.y).
- `rate_torques` — the rate PIDs at 500 Hz: deg/s → roll, pitch, yaw commands saturated to
  ±32767; controller_pid.c negates the yaw command.
- `power_distribution` — the legacy X mix (power_distribution_quadrotor.c): per motor thrust ±
  roll/2 ± pitch/2 ± yaw; the battery compensation (motors.c, motorsCompensateBatteryVoltage: a
  count is a thrust request of count/65536·60 g, turned into the motor voltage
  −0.0006239·g² + 0.088·g, continued along its tangent above full scale, and then into the PWM
  fraction voltage / battery voltage); and the cap that lowers all four by the largest excess
  over 65535 (powerDistributionCap), floored at 0.
- `pwm_rotor_thrusts` — the plant: PWM at the battery voltage through the Förster map, scaled so
  that full PWM gives the vehicle's η_max (`Vehicle.thrust_to_weight`).

Not modelled: the integer truncations of the counts (≤ 1 count), the supervisor, the thrust = 0
reset, the yaw rate mode and yawMaxDelta, a velocity or attitude setpoint mode, and the state
estimator (the loops see the true state).
"""

from __future__ import annotations

import dataclasses
import difflib
import math
from typing import ClassVar

import jax
import jax.numpy as jnp

from dcjax.errors import DcjaxError
from dcjax.model.pwm import COMMAND_MAPS, DEFAULT_VBAT_REF, butterworth2_prewarped
from dcjax.model.vehicle import GRAVITY, Vehicle, max_rotor_thrust

UINT16_MAX = 65535.0
INT16_MAX = 32767.0
THRUST_SCALE = 1000.0          # position_controller_pid.c: thrust counts per unit of vz output
OVERHEAD = 1.10                # rpLimitOverhead and velMaxOverhead
# motors.c, motorsCompensateBatteryVoltage: counts → grams → motor voltage (V)
COMP_GRAMS_FULL = 60.0
COMP_VOLTS_PER_GRAM = 0.088
COMP_VOLTS_PER_GRAM2 = -0.0006239
DEG = 180.0 / math.pi
# Crazyflie motors M1..M4 as dcjax rotors: rotor 1 (front left) is M4, 2 is M3, 3 is M2, 4 is M1
ROTOR_OF_MOTOR = (3, 2, 1, 0)  # index of each dcjax rotor's motor in (M1, M2, M3, M4)

# The gains file's keys: the firmware's parameter names (group.name, as the Crazyflie client
# shows them) or, for compile-time constants, its macro names; each maps to (field, axis).
_AXES3 = ("x", "y", "z")
_RPY = ("roll", "pitch", "yaw")
# The compensation stages (`dcjax.model.firmware_leads`), not in the stock firmware: the names
# a firmware change would give them (a parameter group delayComp), their fields and defaults.
LEAD_PARAMETERS = {"delayComp.posLead": ("position_lead", None),
                   "delayComp.mixLead": ("mixer_lead", None),
                   "delayComp.mixRateTau": ("mixer_lead_tau", None)}
LEAD_DEFAULTS = {"position_lead": 0.0, "mixer_lead": 0.0, "mixer_lead_tau": 0.005}
PARAMETERS: dict[str, tuple[str, int | None]] = {}
for _i, _a in enumerate(_AXES3):
    for _k in ("Kp", "Ki", "Kd"):
        PARAMETERS[f"posCtlPid.{_a}{_k}"] = (f"pos_{_k.lower()}", _i)
        PARAMETERS[f"velCtlPid.v{_a}{_k}"] = (f"vel_{_k.lower()}", _i)
    PARAMETERS[f"posCtlPid.{_a}VelMax"] = ("vel_max", _i)
for _i, _a in enumerate(_RPY):
    for _k in ("kp", "ki", "kd"):
        PARAMETERS[f"pid_attitude.{_a}_{_k}"] = (f"att_{_k}", _i)
        PARAMETERS[f"pid_rate.{_a}_{_k}"] = (f"rate_{_k}", _i)
    PARAMETERS[f"PID_{_a.upper()}_INTEGRATION_LIMIT"] = ("att_ilimit", _i)
    PARAMETERS[f"PID_{_a.upper()}_RATE_INTEGRATION_LIMIT"] = ("rate_ilimit", _i)
PARAMETERS.update({
    "posCtlPid.rLimit": ("rp_limit", 0), "posCtlPid.pLimit": ("rp_limit", 1),
    "posCtlPid.thrustBase": ("thrust_base", None), "posCtlPid.thrustMin": ("thrust_min", None),
    "DEFAULT_PID_INTEGRATION_LIMIT": ("pos_ilimit", None),
    "PID_POS_XY_FILT_CUTOFF": ("pos_filter_hz", 0), "PID_POS_Z_FILT_CUTOFF": ("pos_filter_hz", 1),
    "PID_VEL_XY_FILT_CUTOFF": ("vel_filter_hz", 0), "PID_VEL_Z_FILT_CUTOFF": ("vel_filter_hz", 1),
    "battery_compensation": ("battery_compensation", None),
    "vbat": ("vbat", None),
    **LEAD_PARAMETERS,
})
del _i, _a, _k


@dataclasses.dataclass(frozen=True)
class CrazyfliePid:
    """The firmware cascade's gains and limits, in the firmware's units (a pytree of array
    leaves; `PARAMETERS` names each). Axes: x, y, z for the position and velocity PIDs; roll,
    pitch, yaw for the attitude and rate PIDs.

    Attributes:
        pos_kp: position PIDs' proportional gains, (m/s)/m, (3,).
        pos_ki: position PIDs' integral gains, (m/s)/(m·s), (3,).
        pos_kd: position PIDs' derivative gains, (m/s)/(m/s), (3,).
        vel_kp: velocity PIDs' proportional gains, deg per m/s (x, y) and output units per m/s
            (z), (3,).
        vel_ki: velocity PIDs' integral gains, likewise per m, (3,).
        vel_kd: velocity PIDs' derivative gains, likewise per m/s², (3,).
        pos_ilimit: the position and velocity PIDs' integral limit (pid.h's default).
        vel_max: xVelMax, yVelMax, zVelMax, m/s (the cap is 1.1× these; z at least 0.5).
        rp_limit: rLimit, pLimit, deg.
        thrust_base: thrustBase, counts.
        thrust_min: thrustMin, counts.
        pos_filter_hz: the position PIDs' D-term low-pass cut-offs (xy, z), Hz (0: off).
        vel_filter_hz: the velocity PIDs' D-term low-pass cut-offs (xy, z), Hz (0: off).
        att_kp: attitude PIDs' proportional gains, deg/s per deg, (3,).
        att_ki: attitude PIDs' integral gains, deg/s per deg·s, (3,).
        att_kd: attitude PIDs' derivative gains, deg/s per deg/s, (3,).
        att_ilimit: attitude PIDs' integral limits, deg·s, (3,).
        rate_kp: rate PIDs' proportional gains, counts per deg/s, (3,).
        rate_ki: rate PIDs' integral gains, counts per deg, (3,).
        rate_kd: rate PIDs' derivative gains, counts per deg/s², (3,).
        rate_ilimit: rate PIDs' integral limits, deg, (3,).
        battery_compensation: 1.0 on, 0.0 off.
        vbat: the battery voltage the loop flies at, V.
        position_lead: the position lead τ_f, s (0: off; `dcjax.model.firmware_leads`).
        mixer_lead: the mixer lead τ_η, s (0: off).
        mixer_lead_tau: the time constant of the mixer lead's rate low-pass, s.
    """

    name: ClassVar[str] = "crazyflie_pid"
    parameters: ClassVar[dict] = PARAMETERS

    pos_kp: jax.Array
    pos_ki: jax.Array
    pos_kd: jax.Array
    vel_kp: jax.Array
    vel_ki: jax.Array
    vel_kd: jax.Array
    pos_ilimit: jax.Array
    vel_max: jax.Array
    rp_limit: jax.Array
    thrust_base: jax.Array
    thrust_min: jax.Array
    pos_filter_hz: jax.Array
    vel_filter_hz: jax.Array
    att_kp: jax.Array
    att_ki: jax.Array
    att_kd: jax.Array
    att_ilimit: jax.Array
    rate_kp: jax.Array
    rate_ki: jax.Array
    rate_kd: jax.Array
    rate_ilimit: jax.Array
    battery_compensation: jax.Array
    vbat: jax.Array
    position_lead: jax.Array
    mixer_lead: jax.Array
    mixer_lead_tau: jax.Array


jax.tree_util.register_dataclass(
    CrazyfliePid, data_fields=[f.name for f in dataclasses.fields(CrazyfliePid)], meta_fields=[])

# platform_defaults_cf2.h and platform_defaults.h (legacy propellers), pid.h
FIRMWARE_DEFAULTS = {
    "pos_kp": [2.0, 2.0, 2.0], "pos_ki": [0.0, 0.0, 0.5], "pos_kd": [0.0, 0.0, 0.0],
    "vel_kp": [25.0, 25.0, 25.0], "vel_ki": [1.0, 1.0, 15.0], "vel_kd": [0.0, 0.0, 0.0],
    "pos_ilimit": 5000.0, "vel_max": [1.0, 1.0, 1.0], "rp_limit": [20.0, 20.0],
    "thrust_base": 36000.0, "thrust_min": 20000.0,
    "pos_filter_hz": [20.0, 20.0], "vel_filter_hz": [20.0, 20.0],
    "att_kp": [6.0, 6.0, 6.0], "att_ki": [3.0, 3.0, 1.0], "att_kd": [0.0, 0.0, 0.35],
    "att_ilimit": [20.0, 20.0, 360.0],
    "rate_kp": [250.0, 250.0, 120.0], "rate_ki": [500.0, 500.0, 16.7], "rate_kd": [2.5, 2.5, 0.0],
    "rate_ilimit": [33.3, 33.3, 166.7],
    "battery_compensation": 1.0, "vbat": DEFAULT_VBAT_REF,
    **LEAD_DEFAULTS,
}


def crazyflie_pid(dtype=jnp.float32, **overrides) -> CrazyfliePid:
    """The Crazyflie firmware's PID cascade at its defaults (`FIRMWARE_DEFAULTS`,
    docs/model.md §4b).

    Args:
        dtype: the leaves' dtype.
        **overrides: fields to replace, by field name (`pos_kp=[2.5, 2.5, 2.0]`; by firmware
            parameter name, `dcjax.with_parameters`).

    Returns:
        The `CrazyfliePid`.

    Raises:
        DcjaxError: for an unknown field, naming the fields.
    """
    return firmware_defaults(CrazyfliePid, FIRMWARE_DEFAULTS, dtype, overrides)


def firmware_defaults(cls, defaults: dict, dtype, overrides: dict):
    """A firmware controller `cls` at its `defaults`, fields replaced by `overrides` (an
    unknown field is refused, naming the fields)."""
    unknown = sorted(set(overrides) - set(defaults))
    if unknown:
        raise DcjaxError(f"{cls.name} has no field(s) {unknown}; fields: {sorted(defaults)}")
    values = {**defaults, **overrides}
    return cls(**{k: jnp.asarray(v, dtype) for k, v in values.items()})


def check_parameter_name(cls, name: str, where: str = "") -> None:
    """A DcjaxError for a name that is not one of the firmware controller `cls`'s parameters,
    with the closest match (`where`: the config key it came from, as a prefix)."""
    if name in cls.parameters:
        return
    close = difflib.get_close_matches(name, cls.parameters, n=1)
    hint = f"; did you mean {close[0]!r}?" if close else ""
    raise DcjaxError(f"{where}unknown {cls.name} parameter {name!r}{hint} (the firmware's "
                     f"names: docs/model.md)")


def with_parameters(ctrl, params: dict):
    """A firmware controller with parameters set by their firmware names.

    Args:
        ctrl: a `CrazyfliePid` or `CrazyflieMellinger`.
        params: firmware name → value (`{"posCtlPid.xKp": 2.5}`, `{"ctrlMel.kp_xy": 0.5}`;
            each controller's `PARAMETERS` lists its names).

    Returns:
        A copy of `ctrl` with those parameters set.

    Raises:
        DcjaxError: for an unknown name (with the closest match) or a value that is not a
            finite number (with its name).
    """
    table, controller = type(ctrl).parameters, type(ctrl).name
    fields = {}
    for name, value in params.items():
        check_parameter_name(type(ctrl), name)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(
                value):
            raise DcjaxError(f"{controller} parameter {name!r} = {value!r}: expected a finite "
                             f"number")
        field, axis = table[name]
        current = fields.get(field, getattr(ctrl, field))
        fields[field] = (jnp.asarray(value, current.dtype) if axis is None
                         else current.at[axis].set(value))
    return dataclasses.replace(ctrl, **fields)


# ---- one PID ------------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class PidState:
    """integ, prev_error, and the D filter's two delay elements (d1, d2): each (axes,)."""

    integ: jax.Array
    prev_error: jax.Array
    d1: jax.Array
    d2: jax.Array


jax.tree_util.register_dataclass(
    PidState, data_fields=["integ", "prev_error", "d1", "d2"], meta_fields=[])


def pid_zero(n: int, dtype) -> PidState:
    z = jnp.zeros(n, dtype)
    return PidState(integ=z, prev_error=z, d1=z, d2=z)


def lpf2p_coefficients(cutoff_hz, rate_hz):
    """lpf2p's (b0, b1, b2, a1, a2) per axis (arrays); a cut-off of 0 passes the signal."""
    cutoff = jnp.asarray(cutoff_hz)
    on = cutoff > 0
    (b0, b1, b2), (a1, a2) = butterworth2_prewarped(
        jnp.tan(jnp.pi * jnp.where(on, cutoff, 1.0) / rate_hz))
    one, zero = jnp.ones_like(b0), jnp.zeros_like(b0)
    return (jnp.where(on, b0, one), jnp.where(on, b1, zero), jnp.where(on, b2, zero),
            jnp.where(on, a1, zero), jnp.where(on, a2, zero))


def lpf2p_apply(x, d1, d2, coefficients):
    """One sample through the firmware's lpf2p (direct form II): (y, d1', d2')."""
    b0, b1, b2, a1, a2 = coefficients
    d0 = x - d1 * a1 - d2 * a2
    return d0 * b0 + d1 * b1 + d2 * b2, d0, d1


def wrap_degrees(angle):
    """An angle in degrees wrapped into [−180, 180)."""
    return jnp.mod(angle + 180.0, 360.0) - 180.0


def pid_update(desired, measured, state: PidState, kp, ki, kd, ilimit, output_limit, dt,
               d_filter=None, yaw_axis=None):
    """One pidUpdate per axis: (output, new state). ilimit, output_limit: 0 for none.
    d_filter: lpf2p coefficients for the derivative (None: raw); yaw_axis: a boolean mask of
    the axes whose error is an angle in degrees, wrapped into ±180."""
    error = desired - measured
    if yaw_axis is not None:
        error = jnp.where(yaw_axis, wrap_degrees(error), error)
    deriv = (error - state.prev_error) / dt
    d1, d2 = state.d1, state.d2
    if d_filter is not None:
        deriv, d1, d2 = lpf2p_apply(deriv, d1, d2, d_filter)
    integ = state.integ + error * dt
    integ = jnp.where(ilimit != 0, jnp.clip(integ, -ilimit, ilimit), integ)
    out = kp * error + kd * deriv + ki * integ
    out = jnp.where(output_limit != 0, jnp.clip(out, -output_limit, output_limit), out)
    return out, PidState(integ=integ, prev_error=error, d1=d1, d2=d2)


# ---- the cascade --------------------------------------------------------------------------------

def euler_degrees(quat):
    """(roll, pitch, yaw) in degrees of a unit quaternion (w, x, y, z), Z-Y-X, as the firmware's
    state estimate reports them (before its pitch inversion)."""
    w, x, y, z = quat[0], quat[1], quat[2], quat[3]
    roll = jnp.arctan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = jnp.arcsin(jnp.clip(2.0 * (w * y - z * x), -1.0, 1.0))
    yaw = jnp.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return jnp.stack([roll, pitch, yaw]) * DEG


def to_body_yaw(vec, yaw_deg):
    """The x, y of a world vector in the body-yaw frame (z unchanged)."""
    c, s = jnp.cos(yaw_deg / DEG), jnp.sin(yaw_deg / DEG)
    return jnp.stack([vec[0] * c + vec[1] * s, -vec[0] * s + vec[1] * c, vec[2]])


@dataclasses.dataclass(frozen=True)
class PositionLoopState:
    pos: PidState
    vel: PidState


jax.tree_util.register_dataclass(PositionLoopState, data_fields=["pos", "vel"], meta_fields=[])


def position_velocity(ctrl: CrazyfliePid, setpoint_pos, pos, vel, yaw_deg,
                      state: PositionLoopState, rate_hz):
    """One position-loop tick: (roll°, legacy pitch°, thrust counts), new state.

    The velocity setpoint is the position PIDs' output only (an absolute-position setpoint
    carries no velocity feed-forward)."""
    dt = 1.0 / rate_hz
    xy_z = lambda pair: jnp.stack([pair[0], pair[0], pair[1]])  # noqa: E731
    pos_filter = lpf2p_coefficients(xy_z(ctrl.pos_filter_hz), rate_hz)
    vel_filter = lpf2p_coefficients(xy_z(ctrl.vel_filter_hz), rate_hz)
    vel_cap = OVERHEAD * jnp.stack([ctrl.vel_max[0], ctrl.vel_max[1],
                                    jnp.maximum(ctrl.vel_max[2], 0.5)])
    vel_sp, pos_state = pid_update(to_body_yaw(setpoint_pos, yaw_deg), to_body_yaw(pos, yaw_deg),
                                   state.pos, ctrl.pos_kp, ctrl.pos_ki, ctrl.pos_kd,
                                   ctrl.pos_ilimit, vel_cap, dt, pos_filter)
    out_cap = jnp.stack([OVERHEAD * ctrl.rp_limit[1], OVERHEAD * ctrl.rp_limit[0],
                         jnp.asarray(UINT16_MAX / 2.0 / THRUST_SCALE, vel.dtype)])
    out, vel_state = pid_update(vel_sp, to_body_yaw(vel, yaw_deg), state.vel, ctrl.vel_kp,
                                ctrl.vel_ki, ctrl.vel_kd, ctrl.pos_ilimit, out_cap, dt,
                                vel_filter)
    pitch = jnp.clip(-out[0], -ctrl.rp_limit[1], ctrl.rp_limit[1])
    roll = jnp.clip(-out[1], -ctrl.rp_limit[0], ctrl.rp_limit[0])
    thrust = jnp.clip(jnp.maximum(out[2] * THRUST_SCALE + ctrl.thrust_base, ctrl.thrust_min),
                      0.0, UINT16_MAX)
    return jnp.stack([roll, pitch, thrust]), PositionLoopState(pos=pos_state, vel=vel_state)


def firmware_attitude(quat):
    """The attitude the firmware's loops see: roll, legacy (inverted) pitch, yaw, degrees."""
    rpy = euler_degrees(quat)
    return rpy * jnp.array([1.0, -1.0, 1.0], rpy.dtype)


def firmware_rates(omega_b):
    """The body rates the rate loop sees: gyro x, −y, z in deg/s."""
    return omega_b * DEG * jnp.array([1.0, -1.0, 1.0], omega_b.dtype)


def attitude_rates(ctrl: CrazyfliePid, attitude_d, quat, state: PidState, rate_hz):
    """One attitude tick: desired (roll, legacy pitch, yaw) rates, deg/s, and the new state."""
    yaw = jnp.array([False, False, True])
    zero = jnp.zeros_like(ctrl.att_kp)
    return pid_update(attitude_d, firmware_attitude(quat), state, ctrl.att_kp, ctrl.att_ki,
                      ctrl.att_kd, ctrl.att_ilimit, zero, 1.0 / rate_hz, yaw_axis=yaw)


def rate_torques(ctrl: CrazyfliePid, rates_d, omega_b, state: PidState, rate_hz):
    """One rate tick: the (roll, pitch, yaw) commands in counts, saturated to ±32767, with the
    yaw negated as controller_pid.c does, and the new state."""
    zero = jnp.zeros_like(ctrl.rate_kp)
    out, state = pid_update(rates_d, firmware_rates(omega_b), state, ctrl.rate_kp, ctrl.rate_ki,
                            ctrl.rate_kd, ctrl.rate_ilimit, zero, 1.0 / rate_hz)
    out = jnp.clip(out, -INT16_MAX, INT16_MAX)
    return out * jnp.array([1.0, 1.0, -1.0], out.dtype), state


# The power distribution and the plant's PWM map read only a controller's vbat and
# battery_compensation, which both firmware controllers carry (CrazyfliePid and
# crazyflie_mellinger.CrazyflieMellinger): `ctrl` below is either.


def legacy_mix(thrust, torques):
    """powerDistributionLegacy: per motor (M1..M4) counts from thrust and (roll, pitch, yaw)."""
    r, p, y = 0.5 * torques[0], 0.5 * torques[1], torques[2]
    return jnp.stack([thrust - r + p + y, thrust - r - p - y, thrust + r - p + y,
                      thrust + r + p - y])


def motor_voltage(counts):
    """The motor voltage (V) the firmware's compensation asks for a thrust request in counts:
    g = count/65536·60 grams, V = −0.0006239·g² + 0.088·g (motors.c) up to full scale (65535
    counts, 60 g, 3.03 V), and along that quadratic's tangent above it. The quadratic would
    turn over at 70.5 g and ask less voltage for more thrust; the firmware's compensation asks
    more (the NanoBench logs' motors reach 3.5 V, PWM·vbat/65535, in high-demand moments), and
    a turnover feeds back: a motor that needs more thrust gets less (docs/model.md §4b)."""
    grams = counts / 65536.0 * COMP_GRAMS_FULL
    within = jnp.minimum(grams, COMP_GRAMS_FULL)
    slope = 2.0 * COMP_VOLTS_PER_GRAM2 * COMP_GRAMS_FULL + COMP_VOLTS_PER_GRAM
    return ((COMP_VOLTS_PER_GRAM2 * within + COMP_VOLTS_PER_GRAM) * within
            + slope * jnp.maximum(grams - COMP_GRAMS_FULL, 0.0))


def battery_compensated(ctrl, counts):
    """The PWM of thrust requests in counts: the compensation's motor voltage as a fraction of
    ctrl.vbat (motors.c) where it is on, the counts otherwise; negative counts are 0."""
    counts = jnp.maximum(counts, 0.0)
    compensated = UINT16_MAX * motor_voltage(counts) / ctrl.vbat
    return jnp.where(ctrl.battery_compensation > 0.5, compensated, counts)


def power_cap(pwm):
    """powerDistributionCap: all four lowered by the largest excess over 65535, floored at 0."""
    excess = jnp.maximum(jnp.max(pwm) - UINT16_MAX, 0.0)
    return jnp.maximum(pwm - excess, 0.0)


def power_distribution(ctrl, thrust, torques):
    """The PWM of motors M1..M4 from thrust counts and the rate loop's commands."""
    return power_cap(battery_compensated(ctrl, legacy_mix(thrust, torques)))


def pwm_thrust_scale(vehicle: Vehicle, command_map: str = "forster2015"):
    """The command map's scale at which full PWM at the reference voltage gives η_max."""
    a2, a1, a0 = COMMAND_MAPS[command_map]["coefficients"]
    full = COMMAND_MAPS[command_map]["full_scale"]
    return max_rotor_thrust(vehicle) / ((a2 * full + a1) * full + a0)


def pwm_rotor_thrusts(vehicle: Vehicle, ctrl, pwm):
    """The plant's rotor thrusts (dcjax rotor order), N, of motor PWM (M1..M4) at ctrl.vbat:
    the Förster map of PWM·vbat/vbat_ref, scaled to the vehicle's η_max."""
    a2, a1, a0 = COMMAND_MAPS["forster2015"]["coefficients"]
    c = pwm * (ctrl.vbat / DEFAULT_VBAT_REF)
    thrust = pwm_thrust_scale(vehicle) * ((a2 * c + a1) * c + a0) * (pwm > 0)
    return jnp.stack([thrust[i] for i in ROTOR_OF_MOTOR])


def hover_counts(vehicle: Vehicle, ctrl):
    """The thrust counts (before the mix) at which the plant's four rotors carry its weight:
    the inverse of compensation and map, solved by bisection on [0, 65535]."""
    weight = vehicle.mass * GRAVITY

    def total(counts):
        pwm = battery_compensated(ctrl, jnp.full(4, counts))
        return jnp.sum(pwm_rotor_thrusts(vehicle, ctrl, power_cap(pwm)))

    def step(bounds, _):
        lo, hi = bounds
        mid = 0.5 * (lo + hi)
        below = total(mid) < weight
        return (jnp.where(below, mid, lo), jnp.where(below, hi, mid)), None

    zero = jnp.zeros((), ctrl.vbat.dtype)
    (lo, hi), _ = jax.lax.scan(step, (zero, zero + UINT16_MAX), length=40)
    return 0.5 * (lo + hi)


def initial_position_state(ctrl: CrazyfliePid, hover, position_integral=None
                           ) -> PositionLoopState:
    """The position loop's memory in a steady hover: the z-velocity integrator holding the
    thrust counts `hover` (`hover_counts`) above thrustBase; the position PIDs' integrals at
    `position_integral` (m·s, body-yaw frame, (3,); None: 0); every other term at 0."""
    dtype = ctrl.thrust_base.dtype
    ki_z = ctrl.vel_ki[2]
    integ_z = jnp.where(ki_z > 0, (hover - ctrl.thrust_base)
                        / (THRUST_SCALE * jnp.where(ki_z > 0, ki_z, 1.0)), 0.0)
    vel, pos = pid_zero(3, dtype), pid_zero(3, dtype)
    if position_integral is not None:
        pos = dataclasses.replace(pos, integ=jnp.asarray(position_integral, dtype))
    return PositionLoopState(pos=pos,
                             vel=dataclasses.replace(vel, integ=vel.integ.at[2].set(integ_z)))
