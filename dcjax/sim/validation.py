"""Re-validation of pytrees that may have been built or changed by hand (e.g. with
dataclasses.replace), on concrete values, stacked batches included. The constructors validate
what they build; these guard the entry points that take any pytree."""

from __future__ import annotations

import numpy as np

from dcjax.errors import DcjaxError, check_finite, check_nonnegative, check_positive
from dcjax.model.controllers import Controller, lead_times
from dcjax.model.crazyflie_mellinger import CrazyflieMellinger
from dcjax.model.crazyflie_pid import UINT16_MAX, CrazyfliePid
from dcjax.model.trajectory import Trajectory
from dcjax.model.vehicle import Vehicle


def validate_vehicle(vehicle: Vehicle) -> None:
    """Re-check a Vehicle's values (e.g. one changed with dataclasses.replace); batched is fine."""
    for name in ("mass", "inertia", "arm", "kappa", "motor_gain"):
        check_positive(f"vehicle.{name}", np.asarray(getattr(vehicle, name)))
    for name in ("mixer_delay", "position_delay", "drag_coeff"):
        check_nonnegative(f"vehicle.{name}", np.asarray(getattr(vehicle, name)), "s" if
                          "delay" in name else "")
    check_finite("vehicle.flapping_moment", np.asarray(vehicle.flapping_moment))
    tw = np.asarray(vehicle.thrust_to_weight)
    if not np.all(np.isfinite(tw)) or np.any(tw <= 1.0):
        raise DcjaxError(f"vehicle.thrust_to_weight must be > 1 (able to hover), got {tw.tolist()}")


def validate_controller(ctrl: Controller) -> None:
    """Gains and compensator estimates: finite, non-negative gains, positive Λ, Δ and lead
    times >= 0, switches 0 or 1."""
    for name in ("kp", "kv", "kq", "k_omega"):
        check_positive(f"controller.{name}", np.asarray(getattr(ctrl, name)))
    for name in ("ki", "ki_omega", "kd_omega", "comp_delta_f", "comp_delta_eta",
                 "force_rate_tau", "torque_rate_tau"):
        check_nonnegative(f"controller.{name}", np.asarray(getattr(ctrl, name)))
    for name in ("comp_lambda_f", "comp_lambda_eta"):
        check_positive(f"controller.{name}", np.asarray(getattr(ctrl, name)), "1/s")
    for name in ("use_flatness", "pos_dc", "mixer_dc"):
        v = check_finite(f"controller.{name}", np.asarray(getattr(ctrl, name)))
        if not np.all((v == 0) | (v == 1)):
            raise DcjaxError(f"controller.{name} is a switch and must be 0 or 1, got {v.tolist()}")
    tau_f, tau_eta = lead_times(ctrl)
    check_nonnegative("lead time (Λ_f⁻¹ + Δ_f)", np.asarray(tau_f), "s")
    check_nonnegative("lead time (Λ_η⁻¹ + Δ_η)", np.asarray(tau_eta), "s")


def validate_crazyflie_pid(ctrl: CrazyfliePid, position_hz: float) -> None:
    """The firmware cascade's values: non-negative gains and integral limits, positive caps,
    thrust counts in [0, 65535], D-filter cut-offs below half the position rate, a battery
    above the firmware's 2 V sanity floor, compensation 0 or 1."""
    for name in ("pos_kp", "pos_ki", "pos_kd", "vel_kp", "vel_ki", "vel_kd", "att_kp",
                 "att_ki", "att_kd", "rate_kp", "rate_ki", "rate_kd", "pos_ilimit",
                 "att_ilimit", "rate_ilimit"):
        check_nonnegative(f"crazyflie_pid.{name}", np.asarray(getattr(ctrl, name)))
    for name in ("vel_max", "rp_limit"):
        check_positive(f"crazyflie_pid.{name}", np.asarray(getattr(ctrl, name)))
    for name in ("thrust_base", "thrust_min"):
        v = check_finite(f"crazyflie_pid.{name}", np.asarray(getattr(ctrl, name)))
        if np.any((v < 0) | (v > UINT16_MAX)):
            raise DcjaxError(f"crazyflie_pid.{name} = {v.tolist()} counts: must lie in [0, 65535]")
    for name in ("pos_filter_hz", "vel_filter_hz"):
        v = check_nonnegative(f"crazyflie_pid.{name}", np.asarray(getattr(ctrl, name)), "Hz")
        if np.any(v >= 0.5 * position_hz):
            raise DcjaxError(f"crazyflie_pid.{name} = {v.tolist()} Hz: a D-filter cut-off must "
                             f"be below half the position loop's {position_hz:g} Hz (0: off)")
    validate_battery(ctrl, "crazyflie_pid")
    validate_leads(ctrl, "crazyflie_pid")


MAX_LEAD_S = 0.5       # a lead beyond the position loop's whole lag predicts nothing useful


def validate_leads(ctrl, controller: str) -> None:
    """A firmware controller's compensation stages: leads in [0, MAX_LEAD_S] s, a rate
    low-pass time constant >= 0."""
    for name in ("position_lead", "mixer_lead"):
        v = check_nonnegative(f"{controller}.{name}", np.asarray(getattr(ctrl, name)), "s")
        if np.any(v > MAX_LEAD_S):
            raise DcjaxError(f"{controller}.{name} = {v.tolist()} s: a lead must lie in "
                             f"[0, {MAX_LEAD_S:g}] s")
    check_nonnegative(f"{controller}.mixer_lead_tau", np.asarray(ctrl.mixer_lead_tau), "s")


def validate_battery(ctrl, controller: str) -> None:
    """A firmware controller's battery: above the firmware's 2 V sanity floor, compensation 0
    or 1."""
    vbat = check_finite(f"{controller}.vbat", np.asarray(ctrl.vbat))
    if np.any(vbat < 2.0):
        raise DcjaxError(f"{controller}.vbat = {vbat.tolist()} V: below the firmware's 2 V "
                         f"floor for battery compensation")
    comp = check_finite(f"{controller}.battery_compensation",
                        np.asarray(ctrl.battery_compensation))
    if not np.all((comp == 0) | (comp == 1)):
        raise DcjaxError(f"{controller}.battery_compensation is a switch and must be 0 or 1, "
                         f"got {comp.tolist()}")


def validate_crazyflie_mellinger(ctrl: CrazyflieMellinger) -> None:
    """The Mellinger controller's values: non-negative gains and integral ranges, a positive
    mass and massThrust, and its battery (`validate_battery`)."""
    for name in ("mass", "mass_thrust"):
        check_positive(f"crazyflie_mellinger.{name}", np.asarray(getattr(ctrl, name)))
    for name in ("kp_xy", "kd_xy", "ki_xy", "i_range_xy", "kp_z", "kd_z", "ki_z", "i_range_z",
                 "kR_xy", "kw_xy", "ki_m_xy", "i_range_m_xy", "kR_z", "kw_z", "ki_m_z",
                 "i_range_m_z", "kd_omega_rp"):
        check_nonnegative(f"crazyflie_mellinger.{name}", np.asarray(getattr(ctrl, name)))
    validate_battery(ctrl, "crazyflie_mellinger")
    validate_leads(ctrl, "crazyflie_mellinger")


def validate_firmware_controller(ctrl, position_hz: float) -> None:
    """Either firmware controller's values."""
    if isinstance(ctrl, CrazyflieMellinger):
        validate_crazyflie_mellinger(ctrl)
    else:
        validate_crazyflie_pid(ctrl, position_hz)


def validate_trajectory(traj: Trajectory) -> None:
    for name in ("center", "amplitude", "phase", "yaw"):
        check_finite(f"trajectory.{name}", np.asarray(getattr(traj, name)))
    check_nonnegative("trajectory.omega", np.asarray(traj.omega), "rad/s")
