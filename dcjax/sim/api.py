"""Validated, jitted entry points for one rollout (the friendly face of `dcjax.sim.closed_loop`)."""

from __future__ import annotations

import warnings

import jax
import numpy as np

from dcjax.errors import DcjaxError
from dcjax.model.controllers import Controller
from dcjax.model.crazyflie_mellinger import CrazyflieMellinger
from dcjax.model.crazyflie_pid import CrazyfliePid
from dcjax.model.trajectory import Trajectory, peak_thrust_to_weight
from dcjax.model.vehicle import Vehicle
from dcjax.sim import runner
from dcjax.sim.clock import SimConfig, capacities_for_all, check_delays, check_precision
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
    """Statistics of a batch that never average a diverged rollout in.

    Args:
        metrics: the `Metrics` of a batch (`rollout_batch`'s result; any shape).

    Returns:
        A dict: `rollouts` and `diverged` (counts), and `mean_rmse_m`, `median_rmse_m`,
        `p95_rmse_m`, `max_rmse_m` over the rollouts that did not diverge (m; None when every
        rollout diverged).
    """
    rmse = np.asarray(metrics.rmse, np.float64).ravel()
    ok = ~np.asarray(metrics.diverged).ravel()     # Metrics.diverged covers non-finite RMSE
    kept = rmse[ok]
    stat = lambda f: float(f(kept)) if kept.size else None  # noqa: E731
    return {"rollouts": int(rmse.size), "diverged": int(rmse.size - ok.sum()),
            "mean_rmse_m": stat(np.mean), "median_rmse_m": stat(np.median),
            "p95_rmse_m": stat(lambda x: np.percentile(x, 95)), "max_rmse_m": stat(np.max)}


def _config_for(vehicle, config: SimConfig | None) -> SimConfig:
    """The given config, or (None) the defaults with ring buffers sized from the largest
    delays of the vehicle or batch (an explicit config's capacities are checked, not grown)."""
    if config is not None:
        return config
    delays = np.concatenate([np.ravel(np.asarray(vehicle.position_delay, np.float64)),
                             np.ravel(np.asarray(vehicle.mixer_delay, np.float64))])
    if not (isinstance(vehicle, Vehicle) and np.all(np.isfinite(delays)) and np.all(delays >= 0)):
        return SimConfig()            # the checks that follow name what is wrong
    return capacities_for_all(vehicle, SimConfig())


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
    check_precision(config.dtype)
    check_delays(vehicle, config)          # also refuses loop rates that are not whole ticks


def _validate_values(vehicle, ctrl, traj):
    """The values of a (possibly stacked) vehicle, controller of either kind and trajectory."""
    validate_vehicle(vehicle)
    if isinstance(ctrl, (CrazyfliePid, CrazyflieMellinger)):
        validate_firmware_controller(ctrl, vehicle.position_hz)
    else:
        validate_controller(ctrl)
    validate_trajectory(traj)


def _numpy(tree):
    """Results as NumPy arrays, as `rollout_batch` returns them (the pure `rollout` underneath
    returns JAX arrays: jit, vmap or grad that one)."""
    return jax.tree.map(np.asarray, tree)


def simulate(vehicle: Vehicle, ctrl: Controller | CrazyfliePid | CrazyflieMellinger,
             traj: Trajectory, config: SimConfig | None = None,
             strict_feasibility: bool = False) -> Metrics:
    """Validate the inputs, then fly one rollout (jitted) and return its tracking metrics.

    Args:
        vehicle: the plant, with its true delays and motor lag (`dcjax.crazyflie()`,
            `dcjax.load_vehicle(...)`, ...).
        ctrl: a chapter controller (`dcjax.comb_dc(vehicle)`, ...) or a firmware one
            (`dcjax.crazyflie_pid()`, `dcjax.crazyflie_mellinger()`).
        traj: the reference (`dcjax.circle()`, `dcjax.figure_eight()`, `dcjax.hover()`, ...).
        config: static settings (horizon, physics step, integrator, dtype, ring-buffer
            capacities). A float64 config needs JAX's 64-bit mode on (else a `DcjaxError`).
            Default: `SimConfig()` with its delay buffers sized to the vehicle's delays; a
            config given is checked, and a delay beyond its buffers is refused.
        strict_feasibility: raise, instead of warning, when the reference needs more thrust
            than the vehicle has.

    Returns:
        `Metrics` of NumPy scalars: rmse and max_err (m), diverged, diverged_at (s, −1 when
        never). The first call for a config compiles (seconds); later calls with new values of
        the same shapes do not.

    Raises:
        DcjaxError: for a value out of range, a delay beyond the ring buffers, a loop period
            that is not a whole number of physics steps, or float64 without 64-bit mode.
    """
    config = _config_for(vehicle, config)
    _validate(vehicle, ctrl, traj, config)
    check_feasible(vehicle, traj, config, strict_feasibility)
    return _numpy(runner.single_rollout_program(False)(vehicle, ctrl, traj, config=config))


def simulate_trace(vehicle: Vehicle, ctrl: Controller | CrazyfliePid | CrazyflieMellinger,
                   traj: Trajectory, config: SimConfig | None = None,
                   strict_feasibility: bool = False) -> tuple[Metrics, Trace]:
    """Like `simulate`, also returning the `Trace`: the state, the reference and the motor
    thrusts after every physics step, NumPy arrays of (steps, ...), for plots.

    Args:
        vehicle: as for `simulate`.
        ctrl: as for `simulate`.
        traj: as for `simulate`.
        config: as for `simulate`.
        strict_feasibility: as for `simulate`.

    Returns:
        (`Metrics`, `Trace`).
    """
    config = _config_for(vehicle, config)
    _validate(vehicle, ctrl, traj, config)
    check_feasible(vehicle, traj, config, strict_feasibility)
    return _numpy(runner.single_rollout_program(True)(vehicle, ctrl, traj, config=config))


def rollout_batch(vehicles: Vehicle, ctrls: Controller | CrazyfliePid | CrazyflieMellinger,
                  trajs: Trajectory, config: SimConfig | None = None, devices: list | None = None,
                  chunk_size: int | None = None) -> Metrics:
    """Many rollouts in one compiled call: every leaf carries a leading batch axis (see `stack`).

    Validated, then run by `dcjax.sim.runner.run_batch` (sharded over `devices`, default every
    local device; any batch size). Changing any leaf's values never recompiles; only a new
    batch size or static structure does.

    Args:
        vehicles: stacked `Vehicle`s (`dcjax.stack([...])`), batch size n.
        ctrls: stacked controllers of the same batch size; a leaf without the batch axis, or
            of another length, is a `DcjaxError` naming it.
        trajs: stacked trajectories of the same batch size.
        config: static settings, shared by the batch (default: `SimConfig()` with its delay
            buffers sized to the batch's largest delays).
        devices: the JAX devices to shard over (default: every local device).
        chunk_size: rollouts per compiled call (default: all in one).

    Returns:
        `Metrics` of NumPy arrays (n,), as `simulate` returns NumPy scalars.
    """
    _validate_values(vehicles, ctrls, trajs)
    config = _config_for(vehicles, config)
    return runner.run_batch(vehicles, ctrls, trajs, config, devices=devices,
                            chunk_size=chunk_size)
