"""Controller parameters: the five controllers of O'Connell 2023, Table 5.2, as one law with
switches.

Every controller is the same pytree structure, so all five run side by side in one compiled
program (stack them and vmap). The switches are array leaves:

- position law: (5.9) is (5.18) with K_P = K_v K_p, K_D = K_p + K_v and K_I = 0, so one PID form
  with `ki` = 0 covers both; `pos_dc` turns on the lead of (5.14).
- attitude law: `use_flatness` = 1 gives (5.8) + (5.10) (feed-forward ω_d, ω̇_d); 0 gives the
  regulation PID (5.19). The rate-loop I and D gains are nonzero only for (5.19).
- mixer: `mixer_dc` turns on the lead of (5.17).

The compensators' Λ_f, Δ_f, Λ_η, Δ_η are the controller's estimates of the plant, separate from
the plant's own λ_η, Δ_η, Δ_f in `Vehicle`. (5.14) and (5.17) see them only through the lead
times τ_f = Λ_f⁻¹ + Δ_f and τ_η = Λ_η⁻¹ + Δ_η (see `lead_times`).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from dcjax.errors import DcjaxError, check_nonnegative, check_positive
from dcjax.model.vehicle import Vehicle

CONTROLLER_NAMES = ("casc_pid", "pos_dc", "diff_flat", "mixer_dc", "comb_dc")
CONTROLLER_LABELS = {"casc_pid": "Casc. PID", "pos_dc": "Pos. DC", "diff_flat": "Diff. Flat.",
                     "mixer_dc": "Mixer DC", "comb_dc": "Comb. DC"}


@dataclasses.dataclass(frozen=True)
class Controller:
    """Gains, law switches and compensator estimates (a pytree of array leaves).

    Attributes:
        kp: position gain of (5.7)/(5.9), 1/s.
        kv: velocity gain of (5.9), 1/s.
        ki: position integral gain of (5.18), 1/s³ (0 for (5.9)).
        kq: attitude gain K_q of (5.8)/(5.19), 1/s.
        k_omega: rate gain K_ω = K_Pω, N m s/rad, (3,).
        ki_omega: rate integral gain K_Iω of (5.19), N m/rad, (3,).
        kd_omega: rate derivative gain K_Dω of (5.19), N m s²/rad, (3,).
        use_flatness: 1.0 for (5.8)+(5.10), 0.0 for (5.19).
        pos_dc: 1.0 turns on (5.14).
        mixer_dc: 1.0 turns on (5.17).
        comp_lambda_f: Λ_f = (λ_xy, λ_z), 1/s, (2,).
        comp_delta_f: Δ_f estimate, s.
        comp_lambda_eta: Λ_η estimate, 1/s.
        comp_delta_eta: Δ_η estimate, s.
        force_rate_tau: low-pass time constant on the backward difference ḟ̄ of (5.14), s (0: raw).
        torque_rate_tau: low-pass time constant on the backward difference τ̇ of (5.17), s.
    """

    kp: jax.Array
    kv: jax.Array
    ki: jax.Array
    kq: jax.Array
    k_omega: jax.Array
    ki_omega: jax.Array
    kd_omega: jax.Array
    use_flatness: jax.Array
    pos_dc: jax.Array
    mixer_dc: jax.Array
    comp_lambda_f: jax.Array
    comp_delta_f: jax.Array
    comp_lambda_eta: jax.Array
    comp_delta_eta: jax.Array
    force_rate_tau: jax.Array
    torque_rate_tau: jax.Array


jax.tree_util.register_dataclass(
    Controller, data_fields=[f.name for f in dataclasses.fields(Controller)], meta_fields=[]
)


@dataclasses.dataclass(frozen=True)
class GainSet:
    """One gain set per vehicle (docs/model.md §4), shared by every controller using the same law.

    Rate-loop gains are multiples of the inertia J (per axis), so they scale with the airframe.

    Attributes:
        kp: position gain of (5.7)/(5.9), 1/s.
        kv: velocity gain of (5.9), 1/s.
        ki: position integral gain of (5.18) (Casc. PID only), 1/s³.
        kq: attitude gain K_q of (5.8)/(5.19), 1/s.
        k_omega_per_j: rate gain K_ω over J, 1/s.
        ki_omega_per_j: rate integral gain over J (regulation attitude loops only), 1/s².
        kd_omega_per_j: rate derivative gain over J (regulation attitude loops only).
    """

    kp: float = 2.0
    kv: float = 4.0
    ki: float = 0.3
    kq: float = 20.0
    k_omega_per_j: float = 40.0
    ki_omega_per_j: float = 2.0
    kd_omega_per_j: float = 0.0


DEFAULT_GAINS = {
    "intel_aero": GainSet(k_omega_per_j=40.0, kd_omega_per_j=0.0),
    "crazyflie": GainSet(k_omega_per_j=30.0, kd_omega_per_j=0.5),
}


def default_gains(vehicle: Vehicle) -> GainSet:
    """The documented gain set of a preset; presets' unknown relatives get the Aero set."""
    return DEFAULT_GAINS.get(vehicle.name, DEFAULT_GAINS["intel_aero"])


def lead_times(ctrl: Controller):
    """The lead times of the two predictions, zero where the compensation is switched off.

    Args:
        ctrl: a `Controller`, or a stacked batch of them (leading axis).

    Returns:
        (tau_f, tau_eta): tau_f = (τ_f,xy, τ_f,z) = 1/Λ_f + Δ_f of (5.14), shape (..., 2); and
        tau_eta = 1/Λ_η + Δ_η of (5.17), shape (...); s.
    """
    tau_f = ctrl.pos_dc[..., None] * (1.0 / ctrl.comp_lambda_f + ctrl.comp_delta_f[..., None])
    tau_eta = ctrl.mixer_dc * (1.0 / ctrl.comp_lambda_eta + ctrl.comp_delta_eta)
    return tau_f, tau_eta


def position_lag(ctrl: Controller, motor_gain, position_hz: float, include_hold_delay=True):
    """Λ_f⁻¹ (xy, z), s: the lag the levels below the position loop leave uncompensated (docs/model.md §4).

    T_pos/2 is the mean delay of the position loop's zero-order hold; 1/λ_η the motor lag unless
    (5.17) compensates it; 2/K_q the regulation attitude loop's lag (its error decays at K_q/2).
    Array-valued in `ctrl` and `motor_gain`, so a sweep computes it for a whole batch at once.
    """
    hold = (0.5 / position_hz) if include_hold_delay else 0.0
    motor = (1.0 - ctrl.mixer_dc) / motor_gain
    attitude = (1.0 - ctrl.use_flatness) * 2.0 / ctrl.kq
    return jnp.stack([hold + motor + attitude, hold + motor], axis=-1)


def known_compensation(ctrl: Controller, vehicle: Vehicle, include_hold_delay=True) -> Controller:
    """The compensator estimates set from the plant's delays (Λ_η, Δ_η, Δ_f equal the plant's;
    Λ_f from `position_lag`): the nominal choice of docs/model.md §4, and what a sweep uses when the
    compensators "know the delays"."""
    lag = position_lag(ctrl, vehicle.motor_gain, vehicle.position_hz, include_hold_delay)
    dtype = ctrl.kp.dtype
    return dataclasses.replace(
        ctrl, comp_lambda_f=(1.0 / lag).astype(dtype),
        comp_delta_f=jnp.asarray(vehicle.position_delay, dtype),
        comp_lambda_eta=jnp.asarray(vehicle.motor_gain, dtype),
        comp_delta_eta=jnp.asarray(vehicle.mixer_delay, dtype))


def make_controller(vehicle: Vehicle, *, position_integral: bool, use_flatness: bool, pos_dc: bool,
                    mixer_dc: bool, gains: GainSet | None = None, include_hold_delay: bool = True,
                    force_rate_tau: float = 0.0, torque_rate_tau: float | None = None,
                    dtype=jnp.float32) -> Controller:
    """Build one controller for `vehicle` with nominal compensator estimates (docs/model.md §4)."""
    g = gains or default_gains(vehicle)
    for name in ("kp", "kv", "ki", "kq", "k_omega_per_j"):
        check_positive(f"gains.{name}", getattr(g, name))
    check_nonnegative("gains.ki_omega_per_j", g.ki_omega_per_j)
    check_nonnegative("gains.kd_omega_per_j", g.kd_omega_per_j)
    check_nonnegative("force_rate_tau", force_rate_tau, "s")
    if torque_rate_tau is None:
        torque_rate_tau = 0.5 / vehicle.position_hz
    check_nonnegative("torque_rate_tau", torque_rate_tau, "s")
    if not include_hold_delay and use_flatness and mixer_dc:
        raise DcjaxError("the nominal position-level lag is zero (hold delay off and every lag "
                         "compensated below): set include_hold_delay=True")
    j = vehicle.inertia
    regulation = 0.0 if use_flatness else 1.0
    a = lambda x: jnp.asarray(x, dtype=dtype)  # noqa: E731
    ctrl = Controller(
        kp=a(g.kp), kv=a(g.kv), ki=a(g.ki if position_integral else 0.0), kq=a(g.kq),
        k_omega=a(g.k_omega_per_j * j), ki_omega=a(regulation * g.ki_omega_per_j * j),
        kd_omega=a(regulation * g.kd_omega_per_j * j), use_flatness=a(float(use_flatness)),
        pos_dc=a(float(pos_dc)), mixer_dc=a(float(mixer_dc)),
        comp_lambda_f=a([1.0, 1.0]), comp_delta_f=a(0.0), comp_lambda_eta=a(1.0),
        comp_delta_eta=a(0.0), force_rate_tau=a(force_rate_tau), torque_rate_tau=a(torque_rate_tau),
    )
    return known_compensation(ctrl, vehicle, include_hold_delay)


def casc_pid(vehicle: Vehicle, **kw) -> Controller:
    """Casc. PID: (5.18) + (5.15), regulation attitude (5.19), plain mixer (5.20).

    Args:
        vehicle: the plant: its gain set (`GainSet`, docs/model.md §4), inertia and delays set
            the gains and the compensator estimates.
        **kw: `gains` (a `GainSet` replacing the vehicle's), `include_hold_delay` (count the
            position loop's zero-order hold in Λ_f, default True), `force_rate_tau`,
            `torque_rate_tau` (s; the rate filters of (5.14), (5.17)), `dtype`.

    Returns:
        The `Controller`, its compensator estimates equal to the vehicle's delays.
    """
    return make_controller(vehicle, position_integral=True, use_flatness=False, pos_dc=False,
                           mixer_dc=False, **kw)


def pos_dc(vehicle: Vehicle, **kw) -> Controller:
    """Pos. DC: (5.9) + (5.14) + (5.15), regulation attitude (5.19), plain mixer (5.20).

    Args:
        vehicle: as for `casc_pid`.
        **kw: as for `casc_pid`.

    Returns:
        The `Controller`, its compensator estimates equal to the vehicle's delays.
    """
    return make_controller(vehicle, position_integral=False, use_flatness=False, pos_dc=True,
                           mixer_dc=False, **kw)


def diff_flat(vehicle: Vehicle, **kw) -> Controller:
    """Diff. Flat.: (5.9) + (5.15), flatness attitude (5.8) + (5.10), plain mixer (5.20).

    Args:
        vehicle: as for `casc_pid`.
        **kw: as for `casc_pid`.

    Returns:
        The `Controller`, its compensator estimates equal to the vehicle's delays.
    """
    return make_controller(vehicle, position_integral=False, use_flatness=True, pos_dc=False,
                           mixer_dc=False, **kw)


def mixer_dc(vehicle: Vehicle, **kw) -> Controller:
    """Mixer DC: (5.9) + (5.15), flatness attitude (5.8) + (5.10), compensated mixer (5.17).

    Args:
        vehicle: as for `casc_pid`.
        **kw: as for `casc_pid`.

    Returns:
        The `Controller`, its compensator estimates equal to the vehicle's delays.
    """
    return make_controller(vehicle, position_integral=False, use_flatness=True, pos_dc=False,
                           mixer_dc=True, **kw)


def comb_dc(vehicle: Vehicle, **kw) -> Controller:
    """Comb. DC: (5.9) + (5.14) + (5.15), flatness attitude (5.8) + (5.10), mixer (5.17).

    Args:
        vehicle: as for `casc_pid`.
        **kw: as for `casc_pid`.

    Returns:
        The `Controller`, its compensator estimates equal to the vehicle's delays.
    """
    return make_controller(vehicle, position_integral=False, use_flatness=True, pos_dc=True,
                           mixer_dc=True, **kw)


CONSTRUCTORS = {"casc_pid": casc_pid, "pos_dc": pos_dc, "diff_flat": diff_flat,
                "mixer_dc": mixer_dc, "comb_dc": comb_dc}


def controller(name: str, vehicle: Vehicle, **kw) -> Controller:
    """One of the five controllers by name.

    Args:
        name: one of `CONTROLLER_NAMES` (casc_pid, pos_dc, diff_flat, mixer_dc, comb_dc).
        vehicle: the plant (as for `casc_pid`).
        **kw: as for `casc_pid`.

    Returns:
        The `Controller`.

    Raises:
        DcjaxError: for an unknown name, with the closest match.
    """
    from dcjax.errors import check_choice

    return CONSTRUCTORS[check_choice("controller", name, CONTROLLER_NAMES)](vehicle, **kw)


def lowpass_gain(tau, dt):
    """α of the first-order low-pass y ← y + α(x - y) with time constant tau over dt (tau = 0:
    α = 1, no filter). The floor on tau keeps the gradient finite at tau = 0."""
    return 1.0 - jnp.exp(-dt / jnp.maximum(tau, 1e-9))
