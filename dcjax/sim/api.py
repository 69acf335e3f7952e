"""Validated, jitted entry points for one rollout (the friendly face of `dcjax.sim.closed_loop`)."""

from __future__ import annotations

import warnings

import numpy as np

from dcjax.errors import DcjaxError
from dcjax.model.controllers import Controller
from dcjax.model.crazyflie_mellinger import CrazyflieMellinger
from dcjax.model.crazyflie_pid import CrazyfliePid
from dcjax.model.trajectory import Trajectory, peak_thrust_to_weight
from dcjax.model.vehicle import Vehicle
from dcjax.sim import runner
from dcjax.sim.clock import SimConfig, check_delays
from dcjax.sim.closed_loop import Metrics, Trace
from dcjax.sim.validation import (
    validate_controller,
    validate_firmware_controller,
    validate_trajectory,
    validate_vehicle,
)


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


def batch_summary(metrics: Metrics) -> dict:
    """Statistics of a batch that never average a diverged rollout in: counts, and the mean,
    median and max RMSE over the rollouts that did not diverge (m)."""
    rmse = np.asarray(metrics.rmse, np.float64).ravel()
    ok = ~np.asarray(metrics.diverged).ravel()     # Metrics.diverged covers non-finite RMSE
    kept = rmse[ok]
    stat = lambda f: float(f(kept)) if kept.size else None  # noqa: E731
    return {"rollouts": int(rmse.size), "diverged": int(rmse.size - ok.sum()),
            "mean_rmse_m": stat(np.mean), "median_rmse_m": stat(np.median),
            "p95_rmse_m": stat(lambda x: np.percentile(x, 95)), "max_rmse_m": stat(np.max)}


def _validate(vehicle, ctrl, traj, config):
    if not isinstance(vehicle, Vehicle):
        raise DcjaxError(f"vehicle must be a dcjax.Vehicle, got {type(vehicle).__name__}")
    if not isinstance(ctrl, (Controller, CrazyfliePid, CrazyflieMellinger)):
        raise DcjaxError(f"controller must be a dcjax.Controller, dcjax.CrazyfliePid or "
                         f"dcjax.CrazyflieMellinger, got "
                         f"{type(ctrl).__name__}")
    if not isinstance(traj, Trajectory):
        raise DcjaxError(f"trajectory must be a dcjax.Trajectory, got {type(traj).__name__}")
    if not isinstance(config, SimConfig):
        raise DcjaxError(f"config must be a dcjax.SimConfig, got {type(config).__name__}")
    _validate_values(vehicle, ctrl, traj)
    check_delays(vehicle, config)          # also refuses loop rates that are not whole ticks


def _validate_values(vehicle, ctrl, traj):
    """The values of a (possibly stacked) vehicle, controller of either kind and trajectory."""
    validate_vehicle(vehicle)
    if isinstance(ctrl, (CrazyfliePid, CrazyflieMellinger)):
        validate_firmware_controller(ctrl, vehicle.position_hz)
    else:
        validate_controller(ctrl)
    validate_trajectory(traj)


def simulate(vehicle: Vehicle, ctrl: Controller | CrazyfliePid | CrazyflieMellinger, traj: Trajectory,
             config: SimConfig = SimConfig(), strict_feasibility: bool = False) -> Metrics:
    """Validate the inputs, then fly one rollout (jitted) and return its `Metrics`."""
    _validate(vehicle, ctrl, traj, config)
    check_feasible(vehicle, traj, config, strict_feasibility)
    return runner.single_rollout_program(False)(vehicle, ctrl, traj, config=config)


def simulate_trace(vehicle: Vehicle, ctrl: Controller | CrazyfliePid | CrazyflieMellinger, traj: Trajectory,
                   config: SimConfig = SimConfig(),
                   strict_feasibility: bool = False) -> tuple[Metrics, Trace]:
    """Like `simulate`, also returning the `Trace` (every physics step) for plots."""
    _validate(vehicle, ctrl, traj, config)
    check_feasible(vehicle, traj, config, strict_feasibility)
    return runner.single_rollout_program(True)(vehicle, ctrl, traj, config=config)


def rollout_batch(vehicles: Vehicle, ctrls: Controller | CrazyfliePid | CrazyflieMellinger, trajs: Trajectory,
                  config: SimConfig = SimConfig(), devices=None,
                  chunk_size: int | None = None) -> Metrics:
    """Many rollouts in one compiled call: every leaf carries a leading batch axis (see `stack`).

    Validated, then run by `dcjax.sim.runner.run_batch` (sharded over `devices`, default every
    local device; any batch size). Changing any leaf's values never recompiles; only a new
    batch size or static structure does. Returns `Metrics` of NumPy arrays.
    """
    _validate_values(vehicles, ctrls, trajs)
    return runner.run_batch(vehicles, ctrls, trajs, config, devices=devices,
                            chunk_size=chunk_size)
