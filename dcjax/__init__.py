"""dcjax: a JAX-vectorised, differentiable multirotor simulator with actuation delays.

Builds the model of "First Order Delay Compensation for Nonlinear Control Methods" (O'Connell,
Caltech 2023, ch. 5): rigid body, X-quad mixer, sample-based first-order-plus-dead-time motors,
transport delays as ring buffers in the scan carry, and the five controllers of its Table 5.2.

Quick start::

    import dcjax
    veh = dcjax.crazyflie()
    metrics = dcjax.simulate(veh, dcjax.comb_dc(veh), dcjax.figure_eight())
    print(metrics.rmse)   # m
"""

from dcjax.commands.library import Result, identify, margin, replay, reproduce, sweep, tune
from dcjax.commands.vehicle_file import load_vehicle, vehicle_toml
from dcjax.errors import DcjaxError
from dcjax.model.controllers import (
                                     CONTROLLER_LABELS,
                                     CONTROLLER_NAMES,
                                     Controller,
                                     GainSet,
                                     casc_pid,
                                     comb_dc,
                                     controller,
                                     diff_flat,
                                     lead_times,
                                     mixer_dc,
                                     pos_dc,
)
from dcjax.model.crazyflie_mellinger import CrazyflieMellinger, crazyflie_mellinger
from dcjax.model.crazyflie_pid import CrazyfliePid, crazyflie_pid, with_parameters
from dcjax.model.trajectory import Trajectory, circle, figure_eight, hover, make_trajectory
from dcjax.model.vehicle import Vehicle, crazyflie, intel_aero, make_vehicle
from dcjax.sim.api import batch_summary, rollout_batch, simulate, simulate_trace
from dcjax.sim.clock import SimConfig, check_delays
from dcjax.sim.runner import configure_jax, enable_compilation_cache
from dcjax.sim.closed_loop import Metrics, Trace, rollout, rollout_trace, stack

__version__ = "0.9.0"   # CHANGELOG.md names each release

__all__ = [
    "CONTROLLER_LABELS", "CONTROLLER_NAMES", "Controller", "batch_summary", "DcjaxError",
    "GainSet", "Metrics", "SimConfig", "Trace", "Trajectory", "Vehicle", "casc_pid",
    "check_delays", "circle", "comb_dc", "controller", "crazyflie", "CrazyflieMellinger",
    "crazyflie_mellinger", "CrazyfliePid", "crazyflie_pid", "diff_flat", "figure_eight", "hover", "intel_aero",
    "lead_times", "load_vehicle", "make_trajectory", "make_vehicle", "mixer_dc", "pos_dc",
    "rollout", "rollout_batch", "rollout_trace", "simulate", "simulate_trace", "stack",
    "vehicle_toml", "with_parameters", "replay", "identify", "tune", "margin", "reproduce", "sweep",
    "configure_jax", "enable_compilation_cache", "Result",
]
