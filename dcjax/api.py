"""Validated, jitted entry points for one rollout (the friendly face of `dcjax.closed_loop`)."""

from __future__ import annotations

import warnings

import jax

from dcjax.controllers import Controller
from dcjax.errors import DcjaxError
from dcjax.closed_loop import Metrics, SimConfig, Trace, check_delays, rollout, rollout_trace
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


def _validate(vehicle, ctrl, traj, config):
    if not isinstance(vehicle, Vehicle):
        raise DcjaxError(f"vehicle must be a dcjax.Vehicle, got {type(vehicle).__name__}")
    if not isinstance(ctrl, Controller):
        raise DcjaxError(f"controller must be a dcjax.Controller, got {type(ctrl).__name__}")
    if not isinstance(traj, Trajectory):
        raise DcjaxError(f"trajectory must be a dcjax.Trajectory, got {type(traj).__name__}")
    if not isinstance(config, SimConfig):
        raise DcjaxError(f"config must be a dcjax.SimConfig, got {type(config).__name__}")
    check_delays(vehicle, config)
    from dcjax.closed_loop import loop_structure

    loop_structure(vehicle, config)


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
