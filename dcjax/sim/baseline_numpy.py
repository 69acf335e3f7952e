"""The Casc. PID closed loop re-implemented in NumPy, for honest throughput comparisons.

Two ways to run it, as conventional simulators do:
- `run_numpy_batch`: one NumPy program vectorised over the batch (arrays (B, 3) ...), stepping
  time in a Python loop;
- `run_python_loop`: the same step code called for one rollout at a time, in a Python loop over
  rollouts and over time.

The time loop is written independently of dcjax (same equations, same order of the loops, same
ring-buffer delays); only the initial state (the reference-filled delay lines, not timed) comes
from `dcjax.sim.closed_loop.setup`. A test checks the RMSE against dcjax to 1e-5 in float64.
"""

from __future__ import annotations

import functools

import numpy as np

from dcjax.model.vehicle import GRAVITY
from dcjax.sim.clock import SimConfig, loop_structure
from dcjax.sim.closed_loop import setup

EPS = 1e-12


def _norm(a):
    return np.sqrt(np.sum(a * a, axis=-1, keepdims=True) + EPS)


def _quat_mul(p, q):
    pw, pv, qw, qv = p[:, :1], p[:, 1:], q[:, :1], q[:, 1:]
    w = pw * qw - np.sum(pv * qv, axis=1, keepdims=True)
    return np.concatenate([w, pw * qv + qw * pv + np.cross(pv, qv)], axis=1)


def _quat_rot(q):
    w, x, y, z = q.T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], 1)


def _deriv(p, m, j, state, thrust, torque):
    pos, vel, quat, om = state
    z = _quat_rot(quat)[:, :, 2]
    acc = thrust[:, None] * z / m[:, None] - p["drag"][:, None] * vel / m[:, None]
    acc[:, 2] -= GRAVITY
    qdot = 0.5 * _quat_mul(quat, np.concatenate([np.zeros_like(om[:, :1]), om], 1))
    wdot = (torque - np.cross(om, j * om)) / j
    return vel, acc, qdot, wdot


def _read(buf, tick, whole, frac, ratio):
    cap = buf.shape[1]
    rows = np.arange(buf.shape[0])
    newer = ((tick - whole) // ratio) % cap
    older = ((tick - whole - 1) // ratio) % cap
    return (1 - frac)[:, None] * buf[rows, newer] + frac[:, None] * buf[rows, older]


@functools.lru_cache(maxsize=None)
def batched_setup(config: SimConfig):
    """dcjax's `setup` vmapped over a batch and compiled once per config (op by op it takes
    ~10 s); the NumPy and numba baselines both start from it."""
    import jax

    return jax.jit(jax.vmap(lambda a, b, d: setup(a, b, d, config)))


def _check_supported(config: SimConfig):
    if config.flapping:
        raise ValueError("the NumPy baselines implement the chapter's plant only: "
                         "SimConfig.flapping (the flapping moment) is not in them")


def initial_state(vehicles, ctrls, trajs, config: SimConfig):
    """NumPy copies of dcjax's initial carry and constants for a stacked batch."""
    import jax

    (v, c, t), carry, consts = batched_setup(config)(vehicles, ctrls, trajs)
    to_np = lambda tree: jax.tree.map(lambda x: np.array(x, np.float64), tree)  # noqa: E731
    return to_np(v), to_np(c), to_np(t), to_np(carry), to_np(consts)


def simulate_casc_pid(vehicle, ctrl, traj, carry, consts, loops, dt):
    """Advance a batch of Casc. PID rollouts over the whole horizon. Returns (rmse, max_err)."""
    if np.any(ctrl.use_flatness) or np.any(ctrl.pos_dc) or np.any(ctrl.mixer_dc):
        raise ValueError("the NumPy baseline implements Casc. PID only")
    m, j = vehicle.mass, vehicle.inertia
    p = {"drag": vehicle.drag_coeff}
    b, b_inv, eta_max = consts.alloc, consts.alloc_inv, consts.eta_max
    decays = consts.decays          # per RK4 stage: e^{-λ min(s,σ)}, e^{-λ (s-σ)⁺}
    nf, ff = consts.delay_f[0].astype(np.int64), consts.delay_f[1]
    ne, fe = consts.delay_eta[0].astype(np.int64), consts.delay_eta[1]
    dt_mix = dt * loops.steps_per_mixer
    dt_pos = dt_mix * loops.mixers_per_attitude * loops.attitudes_per_position
    body = carry.body
    pos, vel, quat, om = body.pos.copy(), body.vel.copy(), body.quat.copy(), body.omega_b.copy()
    eta = carry.eta.copy()
    integral_p = carry.position_state.integral.copy()
    prev_force = carry.position_state.prev_force.copy()
    force_rate = carry.position_state.force_rate.copy()
    integral_w = carry.rate_state.integral.copy()
    prev_err = carry.rate_state.prev_err.copy()
    f_line, u_line = carry.force_line.copy(), carry.motor_line.copy()
    kp_pos = (ctrl.kv * ctrl.kp)[:, None]
    kd_pos = (ctrl.kp + ctrl.kv)[:, None]
    q0 = qv = f_d = None
    sum_sq = np.zeros(pos.shape[0])
    max_sq = np.zeros(pos.shape[0])
    amp, omg, ph, ctr = traj.amplitude, traj.omega, traj.phase, traj.center
    gravity_up = np.array([0.0, 0.0, GRAVITY])
    for k in range(loops.n_steps):
        if k % loops.steps_per_position == 0:            # position loop (5.18)
            t = k * dt
            x = omg * t + ph
            s, c = np.sin(x), np.cos(x)
            ref_pos, ref_vel, ref_acc = ctr + amp * s, amp * omg * c, -amp * omg**2 * s
            yaw = traj.yaw[:, 0] + traj.yaw[:, 1] * np.sin(traj.yaw[:, 2] * t + traj.yaw[:, 3])
            p_err, v_err = pos - ref_pos, vel - ref_vel
            integral_p = integral_p + p_err * dt_pos
            force = m[:, None] * (gravity_up + ref_acc - kp_pos * p_err - kd_pos * v_err
                                  - ctrl.ki[:, None] * integral_p)
            force_rate = (force - prev_force) / dt_pos   # force_rate_tau = 0: no filter
            prev_force = force
            packet = np.concatenate([force, force_rate, yaw[:, None]], 1)
            f_line[:, (k // loops.steps_per_position) % f_line.shape[1], :7] = packet
        if k % loops.steps_per_attitude == 0:            # attitude loop (5.15), error of (5.19)
            pk = _read(f_line[:, :, :7], k // loops.steps_per_attitude, nf, ff,
                       loops.attitudes_per_position)
            f_d, yaw = pk[:, :3], pk[:, 6]
            z_d = f_d / _norm(f_d)
            x_c = np.stack([np.cos(yaw), np.sin(yaw), np.zeros_like(yaw)], 1)
            y_d = np.cross(z_d, x_c)
            y_d = y_d / _norm(y_d)
            r_d = np.stack([np.cross(y_d, z_d), y_d, z_d], 2)
            r_err = np.einsum("bki,bkj->bij", r_d, _quat_rot(quat))
            tr = np.trace(r_err, axis1=1, axis2=2)
            q0 = 0.5 * np.sqrt(np.maximum(1 + tr, 0) + EPS)
            qv = 0.5 * np.stack([r_err[:, 2, 1] - r_err[:, 1, 2], r_err[:, 0, 2] - r_err[:, 2, 0],
                                 r_err[:, 1, 0] - r_err[:, 0, 1]], 1) / (2 * q0[:, None])
        if k % loops.steps_per_mixer == 0:               # rate loop (5.19) and mixer (5.20)
            err = om + ctrl.kq[:, None] * qv
            integral_w = integral_w + err * dt_mix
            torque = (-ctrl.k_omega * err - ctrl.kd_omega * (err - prev_err) / dt_mix
                      - ctrl.ki_omega * integral_w)
            prev_err = err
            thrust = np.sum(f_d * _quat_rot(quat)[:, :, 2], 1)
            wrench = np.concatenate([thrust[:, None], torque], 1)
            u = np.clip(np.einsum("bij,bj->bi", b_inv, wrench), 0.0, eta_max[:, None])
            u_line[:, (k // loops.steps_per_mixer) % u_line.shape[1]] = u
        # Δ_η: the command in effect at the step's start (one whole step older), and the one
        # that arrives inside it (the start one only matters when the switch is inside)
        u_s = _read(u_line, k, ne + 1, np.zeros_like(fe), loops.steps_per_mixer)
        u_d = _read(u_line, k, ne, fe, loops.steps_per_mixer)

        def motors(before, after):
            return u_d + after[:, None] * (u_s + before[:, None] * (eta - u_s) - u_d)

        wr = [np.einsum("bij,bj->bi", b, motors(*dec)) for dec in decays]
        state = (pos, vel, quat, om)
        k1 = _deriv(p, m, j, state, wr[0][:, 0], wr[0][:, 1:])
        k2 = _deriv(p, m, j, tuple(s + 0.5 * dt * d for s, d in zip(state, k1)),
                    wr[1][:, 0], wr[1][:, 1:])
        k3 = _deriv(p, m, j, tuple(s + 0.5 * dt * d for s, d in zip(state, k2)),
                    wr[1][:, 0], wr[1][:, 1:])
        k4 = _deriv(p, m, j, tuple(s + dt * d for s, d in zip(state, k3)),
                    wr[2][:, 0], wr[2][:, 1:])
        pos, vel, quat, om = (s + (a + 2 * bb + 2 * cc + d) * (dt / 6)
                              for s, a, bb, cc, d in zip(state, k1, k2, k3, k4))
        quat = quat / _norm(quat)
        eta = motors(*decays[2])
        t = (k + 1) * dt
        sq = np.sum((pos - (ctr + amp * np.sin(omg * t + ph))) ** 2, 1)
        sum_sq += sq
        max_sq = np.maximum(max_sq, sq)
    return np.sqrt(sum_sq / loops.n_steps), np.sqrt(max_sq)


def _subset(tree, idx):
    import jax

    return jax.tree.map(lambda x: x[idx], tree)


def run_numpy_batch(vehicles, ctrls, trajs, config: SimConfig, state=None):
    """Vectorised NumPy over the whole batch. Returns (rmse, max_err) arrays."""
    import jax

    _check_supported(config)
    state = state or initial_state(vehicles, ctrls, trajs, config)
    v, c, t, carry, consts = state
    loops = loop_structure(jax.tree.map(lambda x: x[0], vehicles), config)
    return simulate_casc_pid(v, c, t, carry, consts, loops, config.dt)


def run_python_loop(vehicles, ctrls, trajs, config: SimConfig, state=None):
    """One rollout at a time (batch of 1), as a conventional simulator runs."""
    import jax

    _check_supported(config)
    state = state or initial_state(vehicles, ctrls, trajs, config)
    v, c, t, carry, consts = state
    loops = loop_structure(jax.tree.map(lambda x: x[0], vehicles), config)
    n = v.mass.shape[0]
    out = [simulate_casc_pid(*(_subset(x, slice(i, i + 1)) for x in (v, c, t, carry, consts)),
                             loops, config.dt) for i in range(n)]
    return np.concatenate([o[0] for o in out]), np.concatenate([o[1] for o in out])
