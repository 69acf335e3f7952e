"""Airframes: the physical parameters of O'Connell 2023, Table 5.1, the X-quad allocation (5.5),
rotor limits.

Units are SI throughout. Rates are loop frequencies in Hz, kept as static metadata because they
set the structure of the compiled program (how many physics steps per loop tick); everything a
user may sweep or differentiate is an array leaf.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from dcjax.errors import DcjaxError, check_nonnegative, check_positive, check_scalar, check_shape

GRAVITY = 9.81  # m/s², world z up: g = (0, 0, -GRAVITY)


@dataclasses.dataclass(frozen=True)
class Vehicle:
    """One multirotor and its actuation delays (a pytree; rates are static metadata).

    Attributes:
        mass: kg, scalar.
        inertia: diagonal of J in the body frame, kg m², shape (3,).
        arm: centre-to-rotor distance, m (X configuration, rotors at ±45°).
        kappa: rotor torque/thrust ratio κ, m.
        thrust_to_weight: total max thrust over m|g|; per-rotor limit η_max = TW·m·|g|/4.
        motor_gain: first-order motor gain λ_η of (5.6), 1/s.
        mixer_delay: transport delay Δ_η from mixer to motors, s.
        position_delay: transport delay Δ_f from position loop to attitude loop, s.
        drag_coeff: linear aerodynamic drag f_A = -drag_coeff·v, N s/m (0: the chapter's model).
        flapping_moment: c of the aerodynamic moment τ_A = c·(v_b × e_z) that tilts the vehicle
            away from its horizontal body velocity v_b (blade flapping, rotor drag), N m per m/s
            (0: the chapter's model; flown only with SimConfig.flapping, docs/model.md §1).
        name: preset name, static.
        position_hz: the position loop's rate, Hz, static.
        attitude_hz: the attitude loop's rate, Hz, static.
        mixer_hz: the mixer's (and the rate loop's) rate, Hz, static.
    """

    mass: jax.Array
    inertia: jax.Array
    arm: jax.Array
    kappa: jax.Array
    thrust_to_weight: jax.Array
    motor_gain: jax.Array
    mixer_delay: jax.Array
    position_delay: jax.Array
    drag_coeff: jax.Array
    flapping_moment: jax.Array
    name: str = "custom"
    position_hz: float = 100.0
    attitude_hz: float = 500.0
    mixer_hz: float = 500.0


_DATA_FIELDS = ["mass", "inertia", "arm", "kappa", "thrust_to_weight", "motor_gain",
                "mixer_delay", "position_delay", "drag_coeff", "flapping_moment"]
jax.tree_util.register_dataclass(
    Vehicle, data_fields=_DATA_FIELDS, meta_fields=["name", "position_hz", "attitude_hz", "mixer_hz"]
)


def make_vehicle(*, mass, inertia, arm, kappa, thrust_to_weight, motor_gain, mixer_delay,
                 position_delay, drag_coeff=0.0, flapping_moment=0.0, name="custom",
                 position_hz=100.0, attitude_hz=500.0, mixer_hz=500.0,
                 dtype=jnp.float32) -> Vehicle:
    """A validated `Vehicle` (the `Vehicle` attributes say each quantity's meaning).

    Args:
        mass: kg.
        inertia: kg m², the diagonal (3,) or a diagonal (3, 3) matrix.
        arm: m.
        kappa: m.
        thrust_to_weight: the largest total thrust over the weight m|g|, greater than 1 (so
            that it can hover).
        motor_gain: λ_η, 1/s.
        mixer_delay: Δ_η, s.
        position_delay: Δ_f, s.
        drag_coeff: N s/m.
        flapping_moment: N m per m/s.
        name: a label the outputs carry.
        position_hz: the position loop's rate, Hz.
        attitude_hz: the attitude loop's rate, Hz.
        mixer_hz: the mixer's and rate loop's rate, Hz.
        dtype: the leaves' dtype (`jnp.float32` or `jnp.float64`).

    Returns:
        The `Vehicle`.

    Raises:
        DcjaxError: naming the parameter, its value and what is allowed.
    """
    for label, value in (("mass", mass), ("arm", arm), ("kappa", kappa),
                         ("thrust_to_weight", thrust_to_weight), ("motor_gain", motor_gain),
                         ("mixer_delay", mixer_delay), ("position_delay", position_delay),
                         ("drag_coeff", drag_coeff), ("flapping_moment", flapping_moment)):
        check_scalar(label, value)
    check_positive("mass", mass, "kg")
    inertia = np.asarray(inertia, dtype=np.float64)
    if inertia.shape == (3, 3):
        if not np.allclose(inertia, np.diag(np.diag(inertia))):
            raise DcjaxError(f"inertia must be diagonal in the body frame, got {inertia.tolist()}")
        inertia = np.diag(inertia)
    check_shape("inertia", inertia, (3,))
    if not np.all(inertia > 0):
        raise DcjaxError(f"inertia must be positive definite (all diagonal entries > 0 kg m²), "
                         f"got {inertia.tolist()}")
    j = np.sort(inertia)
    if j[2] > j[0] + j[1] + 1e-12 * j[2]:
        raise DcjaxError(f"inertia {inertia.tolist()} violates the triangle inequality "
                         "(Jz <= Jx + Jy for a physical body)")
    check_positive("arm", arm, "m")
    check_positive("kappa", kappa, "m")
    tw = float(check_positive("thrust_to_weight", thrust_to_weight))
    if tw <= 1.0:
        raise DcjaxError(f"thrust_to_weight must be > 1 (the vehicle must be able to hover), got {tw:g}")
    check_positive("motor_gain", motor_gain, "1/s")
    check_nonnegative("mixer_delay", mixer_delay, "s")
    check_nonnegative("position_delay", position_delay, "s")
    check_nonnegative("drag_coeff", drag_coeff, "N s/m")
    for label, hz in (("position_hz", position_hz), ("attitude_hz", attitude_hz),
                      ("mixer_hz", mixer_hz)):
        check_positive(label, hz, "Hz")
    if not (position_hz <= attitude_hz <= mixer_hz):
        raise DcjaxError(f"loop rates must satisfy position_hz <= attitude_hz <= mixer_hz, got "
                         f"{position_hz:g} <= {attitude_hz:g} <= {mixer_hz:g}")
    as_arr = lambda x: jnp.asarray(x, dtype=dtype)  # noqa: E731
    return Vehicle(mass=as_arr(mass), inertia=as_arr(inertia), arm=as_arr(arm),
                   kappa=as_arr(kappa), thrust_to_weight=as_arr(tw), motor_gain=as_arr(motor_gain),
                   mixer_delay=as_arr(mixer_delay), position_delay=as_arr(position_delay),
                   drag_coeff=as_arr(drag_coeff), flapping_moment=as_arr(flapping_moment),
                   name=name, position_hz=float(position_hz),
                   attitude_hz=float(attitude_hz), mixer_hz=float(mixer_hz))


# Where the multirotors this model describes lie, from a 10 g nano-quadrotor to a 50 kg
# heavy-lift vehicle: a value outside is accepted (the model still flies it) but is more likely
# a unit slip (ms for s, g for kg) than a vehicle. (low, high, unit) per make_vehicle keyword.
TYPICAL_RANGES = {
    "mass": (0.01, 50.0, "kg"),
    "inertia": (1e-6, 10.0, "kg m²"),
    "arm": (0.01, 2.0, "m"),
    "kappa": (1e-4, 0.1, "m"),
    "thrust_to_weight": (1.05, 15.0, ""),
    "motor_gain": (2.0, 500.0, "1/s"),
    "mixer_delay": (0.0, 0.1, "s"),
    "position_delay": (0.0, 0.5, "s"),
    "drag_coeff": (0.0, 10.0, "N s/m"),
    "flapping_moment": (0.0, 0.1, "N m/(m/s)"),
}


def atypical_values(vehicle: Vehicle) -> list[str]:
    """One sentence per parameter of `vehicle` outside TYPICAL_RANGES (empty when none is)."""
    out = []
    for key, (low, high, unit) in TYPICAL_RANGES.items():
        values = np.atleast_1d(np.asarray(getattr(vehicle, key), np.float64))
        if np.all((values >= low) & (values <= high)):
            continue
        shown = ", ".join(f"{v:g}" for v in values)
        out.append(f"{key} = {shown} {unit}".rstrip() + f" is outside the range of real "
                   f"multirotors ({low:g} to {high:g} {unit})".rstrip() + "; check its unit")
    return out


# The presets' make_vehicle keywords (O'Connell 2023, Table 5.1; arm and κ are choices,
# docs/model.md §1).
PRESET_PARAMS = {
    "intel_aero": dict(mass=2.40, inertia=(3.60e-3, 3.60e-3, 7.20e-3), arm=0.30, kappa=0.006,
                       thrust_to_weight=1.43, motor_gain=50.0, mixer_delay=0.002,
                       position_delay=0.020, drag_coeff=0.0, name="intel_aero", position_hz=50.0,
                       attitude_hz=250.0, mixer_hz=500.0),
    "crazyflie": dict(mass=0.033, inertia=(1.57e-5, 1.66e-5, 2.93e-5), arm=0.046,
                      kappa=0.005964552, thrust_to_weight=1.41, motor_gain=20.0,
                      mixer_delay=0.002, position_delay=0.010, drag_coeff=0.0, name="crazyflie",
                      position_hz=100.0, attitude_hz=500.0, mixer_hz=500.0),
}


def intel_aero(dtype=jnp.float32, **overrides) -> Vehicle:
    """Intel Aero Ready-to-Fly (the chapter's Table 5.1). arm and κ are our choices
    (docs/model.md §1).

    Args:
        dtype: the leaves' dtype.
        **overrides: `make_vehicle` arguments that replace the preset's
            (`intel_aero(mixer_delay=0.03)`).

    Returns:
        The `Vehicle`.
    """
    return make_vehicle(dtype=dtype, **{**PRESET_PARAMS["intel_aero"], **overrides})


def crazyflie(dtype=jnp.float32, **overrides) -> Vehicle:
    """Crazyflie 2.0 (the chapter's Table 5.1). arm is our choice, κ is Bitcraze's firmware
    value.

    Args:
        dtype: the leaves' dtype.
        **overrides: `make_vehicle` arguments that replace the preset's
            (`crazyflie(position_delay=0.03, motor_gain=10.0)`).

    Returns:
        The `Vehicle`.
    """
    return make_vehicle(dtype=dtype, **{**PRESET_PARAMS["crazyflie"], **overrides})


PRESETS = {"intel_aero": intel_aero, "crazyflie": crazyflie}


def allocation_matrix(vehicle: Vehicle):
    """B of (5.5): wrench (T, τx, τy, τz) = B η for an X quad.

    Rotor i sits at arm·(cos θi, sin θi, 0) with θ = 45°, 135°, 225°, 315°; diagonal pairs spin
    the same way, so τz = κ·(η1 - η2 + η3 - η4). τ = Σ r_i × (0, 0, η_i) = Σ (y_i η_i, -x_i η_i, 0).
    """
    d = vehicle.arm * (math.sqrt(2.0) / 2.0)
    one = jnp.ones_like(d)
    k = vehicle.kappa
    return jnp.stack([
        jnp.stack([one, one, one, one]),
        jnp.stack([d, d, -d, -d]),
        jnp.stack([-d, d, d, -d]),
        jnp.stack([k, -k, k, -k]),
    ])


def wrench_from_thrusts(vehicle: Vehicle, eta):
    """w = B η (5.5) in closed form, (T, τx, τy, τz) from rotor thrusts η (4,), N.

    Equal to `allocation_matrix(vehicle) @ eta`, written out because under vmap a batched 4x4
    matmul runs as many tiny GEMMs on XLA's CPU backend, and this runs at every RK4 stage.
    """
    d = vehicle.arm * (math.sqrt(2.0) / 2.0)
    e0, e1, e2, e3 = eta[0], eta[1], eta[2], eta[3]
    return jnp.stack([e0 + e1 + e2 + e3, d * (e0 + e1 - e2 - e3), d * (-e0 + e1 + e2 - e3),
                      vehicle.kappa * (e0 - e1 + e2 - e3)])


def allocation_inverse(vehicle: Vehicle):
    """B⁻¹ in closed form (B has orthogonal rows, so B⁻¹ = Bᵀ diag(1/|row|²))."""
    d = vehicle.arm * (math.sqrt(2.0) / 2.0)
    b = allocation_matrix(vehicle)
    row_sq = jnp.stack([4.0 * jnp.ones_like(d), 4.0 * d * d, 4.0 * d * d,
                        4.0 * vehicle.kappa * vehicle.kappa])
    return b.T / row_sq[None, :]


def max_rotor_thrust(vehicle: Vehicle):
    """Per-rotor thrust limit η_max = TW·m·|g|/4, N (docs/model.md §1 choice)."""
    return vehicle.thrust_to_weight * vehicle.mass * GRAVITY / 4.0


def scale_delays(vehicle: Vehicle, scale) -> Vehicle:
    """The plant with every delay-like quantity multiplied by `scale` (docs/model.md §7): Δ_f, Δ_η and
    the motor time constant 1/λ_η (so λ_η is divided by it)."""
    return dataclasses.replace(vehicle, position_delay=vehicle.position_delay * scale,
                               mixer_delay=vehicle.mixer_delay * scale,
                               motor_gain=vehicle.motor_gain / scale)
