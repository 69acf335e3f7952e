"""Re-validation of pytrees that may have been built or changed by hand (e.g. with
dataclasses.replace), on concrete values, stacked batches included. The constructors validate
what they build; these guard the entry points that take any pytree."""

from __future__ import annotations

import numpy as np

from dcjax.errors import DcjaxError, check_finite, check_nonnegative, check_positive
from dcjax.model.controllers import Controller, lead_times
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


def validate_trajectory(traj: Trajectory) -> None:
    for name in ("center", "amplitude", "phase", "yaw"):
        check_finite(f"trajectory.{name}", np.asarray(getattr(traj, name)))
    check_nonnegative("trajectory.omega", np.asarray(traj.omega), "rad/s")
