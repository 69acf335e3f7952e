"""The Crazyflie firmware's Mellinger controller, in dcjax's closed loop (docs/model.md §4c).

Read for its facts (bitcraze/crazyflie-firmware at 2025.12.1,
src/modules/src/controller/controller_mellinger.c, after Mellinger & Kumar, ICRA 2011); the code
is our own. Position and attitude run together at the attitude rate, 500 Hz (dt 2 ms), in SI
units up to the moments, which are in the power distribution's counts:

- `mellinger_force` — F = m·a_sp + kp·e_p + kd·(v_sp − v) + ki·∫e_p, plus m·g on z, with
  e_p = p_sp − p and each integral clamped to ±i_range (xy, z). A NanoBench position setpoint
  carries no velocity or acceleration (v_sp = a_sp = 0); a `Trajectory` gives both.
- `desired_axes` — body z desired along F/|F|, body x from the setpoint yaw (as (5.15)).
- `thrust_command` — massThrust·(F · current body z): counts, not clamped (the power
  distribution's cap handles an excess).
- `attitude_error` — eR = vee(R_dᵀR − RᵀR_d), with no ½, and the pitch component negated for
  the firmware's legacy pitch sign.
- `rate_error` — ew = ω_sp − (gyro.x, −gyro.y, gyro.z) in rad/s, ω_sp = 0 for a position setpoint;
  on roll and pitch the difference of ew between ticks over dt, times kd_omega_rp.
- `moments` — M = −kR·eR + kw·ew + ki_m·∫(−eR) (+ kd_omega_rp·dew/dt on roll, pitch), the integral
  clamped to ±i_range_m; roll = M.x, pitch = M.y, yaw = −M.z, each clamped to ±32 000. While the
  thrust command is ≤ 0 the moments are 0 and every integral is reset.

After the moments, the firmware's legacy power distribution, battery compensation and cap are the
PID cascade's (`crazyflie_pid.power_distribution`): one implementation for both.
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import jax
import jax.numpy as jnp

from dcjax.model.crazyflie_pid import (
    DEG,
    LEAD_DEFAULTS,
    LEAD_PARAMETERS,
    firmware_defaults,
    firmware_rates,
)
from dcjax.model.flatness import desired_rotation
from dcjax.model.pwm import DEFAULT_VBAT_REF
from dcjax.model.rotation import body_z_axis, matmul_tn, normalize, quat_to_rotation
from dcjax.model.vehicle import GRAVITY

MOMENT_LIMIT = 32000.0     # controller_mellinger.c clamps each moment to ±32000 counts

# The firmware's parameter names (group ctrlMel, as the Crazyflie client shows them) → field;
# the fields keep the firmware's names, but massThrust's.
PARAMETERS: dict[str, tuple[str, None]] = {
    f"ctrlMel.{name}": (name, None) for name in (
        "mass", "kp_xy", "kd_xy", "ki_xy", "i_range_xy", "kp_z", "kd_z", "ki_z", "i_range_z",
        "kR_xy", "kw_xy", "ki_m_xy", "i_range_m_xy", "kR_z", "kw_z", "ki_m_z", "i_range_m_z",
        "kd_omega_rp")}
PARAMETERS.update({"ctrlMel.massThrust": ("mass_thrust", None),
                   "battery_compensation": ("battery_compensation", None),
                   "vbat": ("vbat", None), **LEAD_PARAMETERS})


@dataclasses.dataclass(frozen=True)
class CrazyflieMellinger:
    """The Mellinger controller's gains, in the firmware's units (a pytree of scalar leaves;
    `PARAMETERS` names each by its firmware parameter).

    Attributes:
        mass: the mass the controller assumes, kg (the firmware's own value, not the plant's).
        mass_thrust: massThrust, thrust counts per newton.
        kp_xy: position gain, N/m (x, y).
        kd_xy: velocity gain, N/(m/s) (x, y).
        ki_xy: position-integral gain, N/(m·s) (x, y).
        i_range_xy: the x, y position integrals' clamp, m·s.
        kp_z: position gain, N/m (z).
        kd_z: velocity gain, N/(m/s) (z).
        ki_z: position-integral gain, N/(m·s) (z).
        i_range_z: the z position integral's clamp, m·s.
        kR_xy: attitude gain, counts (roll, pitch).
        kw_xy: body-rate gain, counts per rad/s (roll, pitch).
        ki_m_xy: attitude-integral gain, counts per rad·s (roll, pitch).
        i_range_m_xy: the roll, pitch attitude integrals' clamp, rad·s.
        kR_z: attitude gain, counts (yaw).
        kw_z: body-rate gain, counts per rad/s (yaw).
        ki_m_z: attitude-integral gain, counts per rad·s (yaw).
        i_range_m_z: the yaw attitude integral's clamp, rad·s.
        kd_omega_rp: gain on the rate error's change, counts per rad/s² (roll, pitch).
        battery_compensation: the power distribution's battery compensation, 1.0 on, 0.0 off.
        vbat: the battery voltage the loop flies at, V.
        position_lead: the position lead τ_f, s (0: off; `dcjax.model.firmware_leads`).
        mixer_lead: the mixer lead τ_η, s (0: off).
        mixer_lead_tau: the time constant of the mixer lead's rate low-pass, s.
    """

    name: ClassVar[str] = "crazyflie_mellinger"
    parameters: ClassVar[dict] = PARAMETERS

    mass: jax.Array
    mass_thrust: jax.Array
    kp_xy: jax.Array
    kd_xy: jax.Array
    ki_xy: jax.Array
    i_range_xy: jax.Array
    kp_z: jax.Array
    kd_z: jax.Array
    ki_z: jax.Array
    i_range_z: jax.Array
    kR_xy: jax.Array
    kw_xy: jax.Array
    ki_m_xy: jax.Array
    i_range_m_xy: jax.Array
    kR_z: jax.Array
    kw_z: jax.Array
    ki_m_z: jax.Array
    i_range_m_z: jax.Array
    kd_omega_rp: jax.Array
    battery_compensation: jax.Array
    vbat: jax.Array
    position_lead: jax.Array
    mixer_lead: jax.Array
    mixer_lead_tau: jax.Array


jax.tree_util.register_dataclass(
    CrazyflieMellinger, data_fields=[f.name for f in dataclasses.fields(CrazyflieMellinger)],
    meta_fields=[])

# controller_mellinger.c's defaults; mass is CF_MASS of platform_defaults_cf2.h (legacy frame)
FIRMWARE_DEFAULTS = {
    "mass": 0.029, "mass_thrust": 132000.0,
    "kp_xy": 0.4, "kd_xy": 0.2, "ki_xy": 0.05, "i_range_xy": 2.0,
    "kp_z": 1.25, "kd_z": 0.4, "ki_z": 0.05, "i_range_z": 0.4,
    "kR_xy": 70000.0, "kw_xy": 20000.0, "ki_m_xy": 0.0, "i_range_m_xy": 1.0,
    "kR_z": 60000.0, "kw_z": 12000.0, "ki_m_z": 500.0, "i_range_m_z": 1500.0,
    "kd_omega_rp": 200.0,
    "battery_compensation": 1.0, "vbat": DEFAULT_VBAT_REF,
    **LEAD_DEFAULTS,
}


def crazyflie_mellinger(dtype=jnp.float32, **overrides) -> CrazyflieMellinger:
    """The Crazyflie firmware's Mellinger controller at its defaults (`FIRMWARE_DEFAULTS`,
    docs/model.md §4c).

    Args:
        dtype: the leaves' dtype.
        **overrides: fields to replace, by field name (`kp_xy=0.5`; by firmware parameter
            name, `dcjax.with_parameters`).

    Returns:
        The `CrazyflieMellinger`.

    Raises:
        DcjaxError: for an unknown field, naming the fields.
    """
    return firmware_defaults(CrazyflieMellinger, FIRMWARE_DEFAULTS, dtype, overrides)


@dataclasses.dataclass(frozen=True)
class MellingerState:
    """The controller's memory: i_error (3,) the position integrals, m·s (world x, y, z);
    i_error_m (3,) the attitude integrals of −eR, rad·s; prev_ew (2,) the roll and pitch rate
    errors of the last tick, rad/s."""

    i_error: jax.Array
    i_error_m: jax.Array
    prev_ew: jax.Array


jax.tree_util.register_dataclass(
    MellingerState, data_fields=["i_error", "i_error_m", "prev_ew"], meta_fields=[])


def _xy_z(xy, z):
    return jnp.stack([xy, xy, z])


def integrate_position_error(ctrl: CrazyflieMellinger, i_error, error, dt):
    """The position integrals one tick on: ∫e_p + e_p·dt, clamped to ±i_range (xy, z), m·s."""
    limit = _xy_z(ctrl.i_range_xy, ctrl.i_range_z)
    return jnp.clip(i_error + error * dt, -limit, limit)


def mellinger_force(ctrl: CrazyflieMellinger, setpoint_pos, pos, vel, i_error, dt,
                    setpoint_vel=None, setpoint_acc=None):
    """The desired force F (N, world, (3,)) and the new position integrals: F = m·a_sp +
    kp·e_p + kd·(v_sp − v) + ki·∫e_p + m·g·e_z, ∫e_p clamped to ±i_range (xy, z)."""
    zero = jnp.zeros_like(pos)
    setpoint_vel = zero if setpoint_vel is None else setpoint_vel
    setpoint_acc = zero if setpoint_acc is None else setpoint_acc
    error = setpoint_pos - pos
    i_error = integrate_position_error(ctrl, i_error, error, dt)
    force = (ctrl.mass * (setpoint_acc + zero.at[2].set(GRAVITY))
             + _xy_z(ctrl.kp_xy, ctrl.kp_z) * error
             + _xy_z(ctrl.kd_xy, ctrl.kd_z) * (setpoint_vel - vel)
             + _xy_z(ctrl.ki_xy, ctrl.ki_z) * i_error)
    return force, i_error


def desired_axes(force, yaw_deg):
    """R_d (body → world): body z along F/|F|, body x from the setpoint yaw (degrees)."""
    return desired_rotation(normalize(force), yaw_deg / DEG)


def thrust_command(ctrl: CrazyflieMellinger, force, quat):
    """massThrust·(F · current body z), thrust counts."""
    return ctrl.mass_thrust * jnp.dot(force, body_z_axis(quat))


def attitude_error(r_d, quat):
    """eR = vee(R_dᵀR − RᵀR_d) (no ½), its pitch component negated (the legacy pitch sign)."""
    r = quat_to_rotation(quat)
    m = matmul_tn(r_d, r)
    m = m - m.T
    return jnp.stack([m[2, 1], -m[0, 2], m[1, 0]])


def rate_error(omega_b, setpoint_rates=None):
    """ew = ω_sp − (gyro.x, −gyro.y, gyro.z), rad/s, in the firmware's legacy axes
    (ω_sp: (roll, legacy pitch, yaw) rates, rad/s; None: 0, as a position setpoint has)."""
    measured = firmware_rates(omega_b) / DEG
    return (jnp.zeros_like(measured) if setpoint_rates is None else setpoint_rates) - measured


def moments(ctrl: CrazyflieMellinger, e_r, e_w, state: MellingerState, dt):
    """M = −kR·eR + kw·ew + ki_m·∫(−eR) (+ kd_omega_rp·dew/dt on roll, pitch), counts, and the
    new attitude integrals and rate errors."""
    limit = _xy_z(ctrl.i_range_m_xy, ctrl.i_range_m_z)
    i_error_m = jnp.clip(state.i_error_m - e_r * dt, -limit, limit)
    change = jnp.concatenate([(e_w[:2] - state.prev_ew) / dt, jnp.zeros_like(e_w[2:])])
    m = (-_xy_z(ctrl.kR_xy, ctrl.kR_z) * e_r + _xy_z(ctrl.kw_xy, ctrl.kw_z) * e_w
         + _xy_z(ctrl.ki_m_xy, ctrl.ki_m_z) * i_error_m
         + jnp.stack([ctrl.kd_omega_rp, ctrl.kd_omega_rp, jnp.zeros_like(ctrl.kd_omega_rp)])
         * change)
    return m, i_error_m, e_w[:2]


def mellinger_step(ctrl: CrazyflieMellinger, setpoint_pos, setpoint_yaw_deg, pos, vel, quat,
                   omega_b, state: MellingerState, dt, setpoint_vel=None, setpoint_acc=None):
    """One 500 Hz tick: the thrust command (counts), the (roll, pitch, yaw) commands (counts,
    the power distribution's) and the new state. pos, vel: the estimate the controller flies on
    (m, m/s, world); quat (w, x, y, z), omega_b (rad/s, body): the attitude and gyro."""
    force, i_error = mellinger_force(ctrl, setpoint_pos, pos, vel, state.i_error, dt,
                                     setpoint_vel, setpoint_acc)
    thrust = thrust_command(ctrl, force, quat)
    e_r = attitude_error(desired_axes(force, setpoint_yaw_deg), quat)
    m, i_error_m, prev_ew = moments(ctrl, e_r, rate_error(omega_b), state, dt)
    on = thrust > 0
    torques = jnp.where(on, jnp.clip(m * jnp.array([1.0, 1.0, -1.0], m.dtype), -MOMENT_LIMIT,
                                     MOMENT_LIMIT), 0.0)
    # at a thrust command <= 0 the firmware resets every integral (controllerMellingerReset)
    state = MellingerState(i_error=jnp.where(on, i_error, 0.0),
                           i_error_m=jnp.where(on, i_error_m, 0.0), prev_ew=prev_ew)
    return thrust, torques, state


def hover_integral(ctrl: CrazyflieMellinger, hover):
    """The z position integral that holds the thrust counts `hover` in a level hover on the
    setpoint, massThrust·(m·g + ki_z·∫e_z) = hover, clamped to ±i_range_z (m·s)."""
    ki = ctrl.ki_z
    want = jnp.where(ki > 0, (hover / ctrl.mass_thrust - ctrl.mass * GRAVITY)
                     / jnp.where(ki > 0, ki, 1.0), 0.0)
    return jnp.clip(want, -ctrl.i_range_z, ctrl.i_range_z)


def hover_sag(ctrl: CrazyflieMellinger, hover):
    """The steady height error e_z = z_sp − z (m) of a level hover at thrust counts `hover`
    once the z integral has settled (at its clamp if it cannot hold the thrust):
    massThrust·(m·g + kp_z·e_z + ki_z·∫e_z) = hover."""
    held = ctrl.mass * GRAVITY + ctrl.ki_z * hover_integral(ctrl, hover)
    return (hover / ctrl.mass_thrust - held) / ctrl.kp_z


def initial_state(ctrl: CrazyflieMellinger, hover, position_integral=None,
                  rates=None) -> MellingerState:
    """The controller's memory at a start: position integrals at `position_integral` (m·s,
    world, (3,)), or in a hover at thrust counts `hover` (z at `hover_integral`); attitude
    integrals at 0 (the plant has no trim to hold); the last rate errors those of body rates
    `rates` (rad/s; None: at rest)."""
    dtype = ctrl.mass.dtype
    if position_integral is None:
        i_error = jnp.zeros(3, dtype).at[2].set(hover_integral(ctrl, hover))
    else:
        i_error = jnp.asarray(position_integral, dtype)
    prev = jnp.zeros(2, dtype) if rates is None else rate_error(rates)[:2]
    return MellingerState(i_error=i_error, i_error_m=jnp.zeros(3, dtype), prev_ew=prev)
