"""Synthetic flights for the replay and tune tests: a setpoint track flown by a firmware
controller on the Crazyflie preset and written as a NanoBench log."""

import jax
import jax.numpy as jnp
import numpy as np

from dcjax.commands.vehicle_file import vehicle_toml
from dcjax.model.crazyflie_pid import crazyflie_pid
from dcjax.model.trajectory import SetpointTrack
from dcjax.model.vehicle import crazyflie
from dcjax.sim.clock import SimConfig, capacities_for_all
from dcjax.sim.closed_loop import rollout_trace
from dcjax.sysid.synthetic import write_replay_log

F64 = jnp.float64


def track(sp, start_pos, estimate_error=None) -> SetpointTrack:
    """A held setpoint sampled at 100 Hz from rest at start_pos, level, with no position-loop
    memory; the estimate's error (N, 6) the loop flies on (None: none)."""
    n = sp.shape[0]
    times = np.arange(n) * 0.01
    error = np.zeros((n, 6)) if estimate_error is None else estimate_error
    return SetpointTrack(times=jnp.asarray(times), pos=jnp.asarray(sp), yaw=jnp.zeros(n, F64),
                         start_pos=jnp.asarray(start_pos, F64), start_vel=jnp.zeros(3, F64),
                         start_quat=jnp.array([1.0, 0.0, 0.0, 0.0], F64),
                         start_omega=jnp.zeros(3, F64), stop=jnp.asarray(times[-1], F64),
                         start_position_integral=jnp.zeros(3, F64),
                         estimate_error=jnp.asarray(error, F64))


def fly_and_log(track, folder, name, controller=crazyflie_pid):
    """The track flown by a firmware controller (default crazyflie_pid) on the preset at thrust
    to weight 2, written as a NanoBench log after 0.5 s on the ground; (log, plant file,
    trace)."""
    with jax.enable_x64(True):
        v = crazyflie(F64, thrust_to_weight=2.0)
        ctrl = controller(F64)
        config = capacities_for_all([v], SimConfig(duration=track.times.shape[0] * 0.01,
                                                   dtype="float64", divergence_bound=5.0))
        _, trace = jax.jit(rollout_trace, static_argnames="config")(v, ctrl, track,
                                                                    config=config)
        log = folder / f"{name}.csv"
        write_replay_log(str(log), v, ctrl, track, trace, config)
        plant = folder / "plant.toml"
        plant.write_text(vehicle_toml(v))
    return log, plant, trace


def circle_setpoints(n=600, radius=0.5, period=6.0, start_s=0.0):
    """A circle at 1 m, begun after start_s (held at its start until then), sampled at 100 Hz."""
    phase = np.maximum(np.arange(n) * 0.01 - start_s, 0.0) * 2.0 * np.pi / period
    return np.stack([radius * np.cos(phase), radius * np.sin(phase), np.ones(n)], -1)
