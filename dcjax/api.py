"""Validated, jitted entry points for one rollout (the friendly face of `dcjax.closed_loop`)."""

from __future__ import annotations

import warnings

import jax
import numpy as np

from dcjax.controllers import Controller
from dcjax.errors import DcjaxError
from dcjax.closed_loop import (Metrics, SimConfig, Trace, check_delays, loop_structure, rollout,
                               rollout_trace)
from dcjax.trajectory import Trajectory, peak_thrust_to_weight
from dcjax.vehicle import Vehicle

_jit_rollout = jax.jit(rollout, static_argnames=("config",))
_jit_rollout_trace = jax.jit(rollout_trace, static_argnames=("config",))


def check_feasible(vehicle: Vehicle, traj: Trajectory, config: SimConfig,
                   strict: bool = False) -> float:
    """Peak thrust-to-weight the reference needs; warn (or raise, strict) beyond the vehicle's."""
    need = peak_thrust_to_weight(traj, config.duration)
    have = float(vehicle.thrust_to_weight)
    if need > have:
        msg = (f"the trajectory needs a peak thrust-to-weight of {need:.3f} but the vehicle has "
               f"{have:.3f}: the rotors will saturate")
        if strict:
            raise DcjaxError(msg)
        warnings.warn(msg, stacklevel=3)
    return need


def validate_vehicle(vehicle: Vehicle) -> None:
    """Re-check a Vehicle's values (e.g. one changed with dataclasses.replace); batched is fine."""
    from dcjax.errors import check_nonnegative, check_positive

    for name in ("mass", "inertia", "arm", "kappa", "motor_gain"):
        check_positive(f"vehicle.{name}", np.asarray(getattr(vehicle, name)))
    for name in ("mixer_delay", "position_delay", "drag_coeff"):
        check_nonnegative(f"vehicle.{name}", np.asarray(getattr(vehicle, name)), "s" if
                          "delay" in name else "")
    tw = np.asarray(vehicle.thrust_to_weight)
    if not np.all(np.isfinite(tw)) or np.any(tw <= 1.0):
        raise DcjaxError(f"vehicle.thrust_to_weight must be > 1 (able to hover), got {tw.tolist()}")


def validate_controller(ctrl: Controller) -> None:
    """Gains and compensator estimates: finite, non-negative gains, positive Λ, Δ and lead
    times >= 0, switches 0 or 1."""
    from dcjax.controllers import lead_times
    from dcjax.errors import check_finite, check_nonnegative, check_positive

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
    from dcjax.errors import check_finite, check_nonnegative

    for name in ("center", "amplitude", "phase", "yaw"):
        check_finite(f"trajectory.{name}", np.asarray(getattr(traj, name)))
    check_nonnegative("trajectory.omega", np.asarray(traj.omega), "rad/s")


def batch_summary(metrics: Metrics) -> dict:
    """Statistics of a batch that never average a diverged rollout in: counts, and the mean,
    median and max RMSE over the rollouts that did not diverge (m)."""
    rmse = np.asarray(metrics.rmse, np.float64)
    ok = ~np.asarray(metrics.diverged) & np.isfinite(rmse)
    kept = rmse[ok]
    return {"rollouts": int(rmse.size), "diverged": int(rmse.size - ok.sum()),
            "excluded_from_stats": int(rmse.size - ok.sum()),
            "mean_rmse_m": float(kept.mean()) if kept.size else None,
            "median_rmse_m": float(np.median(kept)) if kept.size else None,
            "max_rmse_m": float(kept.max()) if kept.size else None}


def _validate(vehicle, ctrl, traj, config):
    if not isinstance(vehicle, Vehicle):
        raise DcjaxError(f"vehicle must be a dcjax.Vehicle, got {type(vehicle).__name__}")
    if not isinstance(ctrl, Controller):
        raise DcjaxError(f"controller must be a dcjax.Controller, got {type(ctrl).__name__}")
    if not isinstance(traj, Trajectory):
        raise DcjaxError(f"trajectory must be a dcjax.Trajectory, got {type(traj).__name__}")
    if not isinstance(config, SimConfig):
        raise DcjaxError(f"config must be a dcjax.SimConfig, got {type(config).__name__}")
    validate_vehicle(vehicle)
    validate_controller(ctrl)
    validate_trajectory(traj)
    loop_structure(vehicle, config)
    check_delays(vehicle, config)


def simulate(vehicle: Vehicle, ctrl: Controller, traj: Trajectory,
             config: SimConfig = SimConfig(), strict_feasibility: bool = False) -> Metrics:
    """Validate the inputs, then fly one rollout (jitted) and return its `Metrics`."""
    _validate(vehicle, ctrl, traj, config)
    check_feasible(vehicle, traj, config, strict_feasibility)
    return _jit_rollout(vehicle, ctrl, traj, config=config)


def simulate_trace(vehicle: Vehicle, ctrl: Controller, traj: Trajectory,
                   config: SimConfig = SimConfig(),
                   strict_feasibility: bool = False) -> tuple[Metrics, Trace]:
    """Like `simulate`, also returning the `Trace` (every physics step) for plots."""
    _validate(vehicle, ctrl, traj, config)
    check_feasible(vehicle, traj, config, strict_feasibility)
    return _jit_rollout_trace(vehicle, ctrl, traj, config=config)
