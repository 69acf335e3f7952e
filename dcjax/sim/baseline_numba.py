"""dcjax's whole closed loop as a compiled numba program: the baseline a user would pick instead.

Every controller of O'Connell 2023, Table 5.2 (the same switched law as
`dcjax.model.controllers`), both presets, both delay semantics ("exact" and "interpolate"), the
same ring buffers and the same RK4 with the motors' lag solved exactly inside the step. One
rollout is plain scalar code (3-vectors are tuples, which LLVM keeps in registers);
`numba.prange` runs rollouts in parallel over the cores.
float32 and float64 are separate compilations whose every constant has the program's dtype, so
the float32 program really computes in float32 (a test reads numba's type map).

Only the initial state (the reference-filled delay lines, not timed) comes from
`dcjax.sim.closed_loop.setup`; the time loop is written independently of dcjax, in the order of
docs/model.md §2 (position → attitude → mixer → physics). A test checks the RMSE against dcjax
to 1e-5 in float64.

`dcjax bench` times it beside dcjax; `python benchmarks/numba_baseline.py` runs it alone. numba
is an optional dependency (`pip install -e ".[bench]"`), imported only when a program is built.
"""

from __future__ import annotations

import math
import time

import numpy as np

from dcjax.model.vehicle import GRAVITY

# Per-rollout vehicle row (all in the program's dtype): mass, J, drag, η_max, the closed-form
# allocation (d = arm/√2, κ), B⁻¹ row-major, the motor decays per RK4 stage (before, after the
# switch at stage times 0, dt/2, dt), and the fractional parts of the two delay reads.
V_MASS, V_J, V_DRAG, V_ETA_MAX, V_D, V_KAPPA, V_BINV, V_DECAY, V_FRAC_F, V_FRAC_ETA = (
    0, 1, 4, 5, 6, 7, 8, 24, 30, 31)
V_WIDTH = 32
# Controller row: kp, kv, ki, kq, K_ω (3), K_Iω (3), K_Dω (3), use_flatness, the lead times
# τ_f (xy, z) of (5.14) and τ_η of (5.17), and the low-pass gains of ḟ̄ and τ̇.
(C_KP, C_KV, C_KI, C_KQ, C_KW, C_KIW, C_KDW, C_FLAT, C_TAU_F, C_TAU_ETA, C_ALPHA_F,
 C_ALPHA_T) = (0, 1, 2, 3, 4, 7, 10, 13, 14, 16, 17, 18)
C_WIDTH = 19
# Trajectory row: centre, amplitude, ω, phase (3 each) and yaw (offset, amplitude, ω, phase).
T_CENTER, T_AMP, T_OMEGA, T_PHASE, T_YAW = 0, 3, 6, 9, 12
T_WIDTH = 16
# State row: p, v, q, ω, η, position loop (∫p̃, f̄ previous, ḟ̄), rate loop (∫ω̃, ω̃ previous),
# mixer (τ previous, τ̇), the held attitude command (f_d, ḟ̄, q̃0, q̃v, R̃ᵀω_d, R̃ᵀω̇_d) and u′.
(S_POS, S_VEL, S_QUAT, S_OMEGA, S_ETA, S_INT_P, S_PREV_F, S_FRATE, S_INT_W, S_PREV_ERR,
 S_PREV_TAU, S_TRATE, S_CMD_F, S_CMD_FRATE, S_CMD_Q0, S_CMD_QV, S_CMD_WFF, S_CMD_WDFF,
 S_UCMD) = (0, 3, 6, 10, 13, 17, 20, 23, 26, 29, 32, 35, 38, 41, 44, 45, 48, 51, 54)
S_WIDTH = 58

_PROGRAMS: dict = {}


def _build(dtype):
    """Compile the closed loop for one dtype (every literal is a constant of that dtype)."""
    import numba

    F = np.dtype(dtype).type
    ZERO, HALF, ONE, TWO, SIX = F(0.0), F(0.5), F(1.0), F(2.0), F(6.0)
    EPS, G = F(1e-12), F(GRAVITY)
    jit = numba.njit(cache=False, fastmath=False, error_model="numpy")

    @jit
    def add(a, b):
        return (a[0] + b[0], a[1] + b[1], a[2] + b[2])

    @jit
    def sub(a, b):
        return (a[0] - b[0], a[1] - b[1], a[2] - b[2])

    @jit
    def scale(s, a):
        return (s * a[0], s * a[1], s * a[2])

    @jit
    def mul(a, b):
        return (a[0] * b[0], a[1] * b[1], a[2] * b[2])

    @jit
    def dot(a, b):
        return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]

    @jit
    def cross(a, b):
        return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])

    @jit
    def safe_norm(a):
        return np.sqrt(dot(a, a) + EPS)

    @jit
    def normalize(a):
        return scale(ONE / safe_norm(a), a)

    @jit
    def vec(row, i):
        return (row[i], row[i + 1], row[i + 2])

    @jit
    def rotation_columns(q):
        """Columns of R(q), body → world."""
        w, x, y, z = q
        return ((ONE - TWO * (y * y + z * z), TWO * (x * y + w * z), TWO * (x * z - w * y)),
                (TWO * (x * y - w * z), ONE - TWO * (x * x + z * z), TWO * (y * z + w * x)),
                (TWO * (x * z + w * y), TWO * (y * z - w * x), ONE - TWO * (x * x + y * y)))

    @jit
    def matvec(cols, v):
        return add(add(scale(v[0], cols[0]), scale(v[1], cols[1])), scale(v[2], cols[2]))

    @jit
    def matvec_t(cols, v):
        return (dot(cols[0], v), dot(cols[1], v), dot(cols[2], v))

    @jit
    def unit_derivatives(w, dw, ddw):
        """w/|w| and its first two time derivatives (dcjax.model.flatness.unit_vector_derivatives)."""
        n = safe_norm(w)
        u = scale(ONE / n, w)
        dn = dot(u, dw)
        du = scale(ONE / n, sub(dw, scale(dn, u)))
        ddn = dot(du, dw) + dot(u, ddw)
        ddu = scale(ONE / n, sub(sub(ddw, scale(TWO * dn, du)), scale(ddn, u)))
        return u, du, ddu

    @jit
    def sinusoid(amp, om, x):
        """A sin(x) and its first four time derivatives (x = ωt + φ)."""
        sn, cs = np.sin(x), np.cos(x)
        return (amp * sn, amp * om * cs, -(amp * om * om * sn), -(amp * om * om * om * cs),
                amp * om * om * om * om * sn)

    @jit
    def axis(trow, i, t):
        return sinusoid(trow[T_AMP + i], trow[T_OMEGA + i], trow[T_OMEGA + i] * t + trow[T_PHASE + i])

    @jit
    def reference(trow, t):
        """p_d and its derivatives to snap, ψ_d and two derivatives at time t."""
        x, y, z = axis(trow, 0, t), axis(trow, 1, t), axis(trow, 2, t)
        ya, yw = trow[T_YAW + 1], trow[T_YAW + 2]
        yaw = sinusoid(ya, yw, yw * t + trow[T_YAW + 3])
        pos = (trow[T_CENTER] + x[0], trow[T_CENTER + 1] + y[0], trow[T_CENTER + 2] + z[0])
        return (pos, (x[1], y[1], z[1]), (x[2], y[2], z[2]), (x[3], y[3], z[3]),
                (x[4], y[4], z[4]), trow[T_YAW] + yaw[0], yaw[1], yaw[2])

    @jit
    def flat_rates(acc, jerk, snap, yaw, yaw_rate, yaw_acc):
        """ω_d and ω̇_d (body) of the reference, by differential flatness (dcjax.model.flatness)."""
        z, dz, ddz = unit_derivatives((acc[0], acc[1], acc[2] + G), jerk, snap)
        c, s = np.cos(yaw), np.sin(yaw)
        x_c, x_perp = (c, s, ZERO), (-s, c, ZERO)
        dx_c = scale(yaw_rate, x_perp)
        ddx_c = sub(scale(yaw_acc, x_perp), scale(yaw_rate * yaw_rate, x_c))
        w = cross(z, x_c)
        dw = add(cross(dz, x_c), cross(z, dx_c))
        ddw = add(add(cross(ddz, x_c), scale(TWO, cross(dz, dx_c))), cross(z, ddx_c))
        y, dy, ddy = unit_derivatives(w, dw, ddw)
        x = cross(y, z)
        dx = add(cross(dy, z), cross(y, dz))
        ddx = add(add(cross(ddy, z), scale(TWO, cross(dy, dz))), cross(y, ddz))
        # vee(Rᵀ Ṙ) and vee(Rᵀ R̈), with R = [x y z] by columns
        omega = scale(HALF, (dot(z, dy) - dot(y, dz), dot(x, dz) - dot(z, dx),
                             dot(y, dx) - dot(x, dy)))
        omega_dot = scale(HALF, (dot(z, ddy) - dot(y, ddz), dot(x, ddz) - dot(z, ddx),
                                 dot(y, ddx) - dot(x, ddy)))
        return omega, omega_dot

    @jit
    def attitude(f_d, yaw, omega_d, omega_dot_d, quat):
        """(5.15) and the error quaternion of R̃ = R_dᵀR, with R̃ᵀω_d, R̃ᵀω̇_d (dcjax.model.attitude)."""
        z_d = normalize(f_d)
        y_d = normalize(cross(z_d, (np.cos(yaw), np.sin(yaw), ZERO)))
        rd = (cross(y_d, z_d), y_d, z_d)
        r = rotation_columns(quat)
        tr = dot(rd[0], r[0]) + dot(rd[1], r[1]) + dot(rd[2], r[2])
        q0 = HALF * np.sqrt(max(ONE + tr, ZERO) + EPS)
        vee = scale(HALF, (dot(rd[2], r[1]) - dot(rd[1], r[2]), dot(rd[0], r[2]) - dot(rd[2], r[0]),
                           dot(rd[1], r[0]) - dot(rd[0], r[1])))
        qv = scale(ONE / (TWO * q0), vee)
        # R̃ᵀx = Rᵀ(R_d x)
        return q0, qv, matvec_t(r, matvec(rd, omega_d)), matvec_t(r, matvec(rd, omega_dot_d))

    @jit
    def deriv(vrow, vel, quat, omega, wrench):
        """(5.1)-(5.2): v̇, q̇, ω̇ (ṗ = v)."""
        m = vrow[V_MASS]
        j = vec(vrow, V_J)
        w, x, y, z = quat
        body_z = (TWO * (x * z + w * y), TWO * (y * z - w * x), ONE - TWO * (x * x + y * y))
        thrust, torque = wrench[0], (wrench[1], wrench[2], wrench[3])
        f = sub(scale(thrust, body_z), scale(vrow[V_DRAG], vel))
        acc = (f[0] / m, f[1] / m, f[2] / m - G)
        ox, oy, oz = omega
        qdot = (HALF * (-(x * ox) - y * oy - z * oz), HALF * (w * ox + y * oz - z * oy),
                HALF * (w * oy + z * ox - x * oz), HALF * (w * oz + x * oy - y * ox))
        gyro = cross(omega, mul(j, omega))
        wdot = ((torque[0] - gyro[0]) / j[0], (torque[1] - gyro[1]) / j[1],
                (torque[2] - gyro[2]) / j[2])
        return acc, qdot, wdot

    @jit
    def rotor_wrench(vrow, eta):
        """w = B η in closed form (dcjax.model.vehicle.wrench_from_thrusts)."""
        d, k = vrow[V_D], vrow[V_KAPPA]
        e0, e1, e2, e3 = eta
        return (e0 + e1 + e2 + e3, d * (e0 + e1 - e2 - e3), d * (-e0 + e1 + e2 - e3),
                k * (e0 - e1 + e2 - e3))

    @jit
    def lag(eta, u_start, u_end, before, after):
        return u_end + after * (u_start + before * (eta - u_start) - u_end)

    @jit
    def motors(vrow, stage, eta, u_start, u_end):
        """(5.6) solved exactly over the stage, u′ switching from u_start to u_end."""
        b, a = vrow[V_DECAY + 2 * stage], vrow[V_DECAY + 2 * stage + 1]
        return (lag(eta[0], u_start[0], u_end[0], b, a), lag(eta[1], u_start[1], u_end[1], b, a),
                lag(eta[2], u_start[2], u_end[2], b, a), lag(eta[3], u_start[3], u_end[3], b, a))

    @jit
    def read4(line, newer, older, frac):
        """(1 - f)·line[newer] + f·line[older] for a 4-wide ring buffer."""
        g = ONE - frac
        return (g * line[newer, 0] + frac * line[older, 0], g * line[newer, 1] + frac * line[older, 1],
                g * line[newer, 2] + frac * line[older, 2], g * line[newer, 3] + frac * line[older, 3])

    @jit
    def read3(line, newer, older, frac, i):
        g = ONE - frac
        return (g * line[newer, i] + frac * line[older, i],
                g * line[newer, i + 1] + frac * line[older, i + 1],
                g * line[newer, i + 2] + frac * line[older, i + 2])

    @jit
    def slots(tick, whole, per_slot, cap):
        return ((tick - whole) // per_slot) % cap, ((tick - whole - 1) // per_slot) % cap

    @jit
    def rollout(vrow, crow, trow, srow, f_line, u_line, nf, ne, loops, dt, bound_sq):
        """One rollout over the whole horizon. Returns (rmse, max_err, diverged_at)."""
        steps_per_mixer, mixers_per_attitude, attitudes_per_position, position_ticks = loops
        steps_per_attitude = steps_per_mixer * mixers_per_attitude
        steps_per_position = steps_per_attitude * attitudes_per_position
        n_steps = steps_per_position * position_ticks
        dt_mix = dt * F(steps_per_mixer)
        dt_pos = dt * F(steps_per_position)
        cap_f, cap_e = f_line.shape[0], u_line.shape[0]
        m, j = vrow[V_MASS], vec(vrow, V_J)
        kp, kv, ki, kq = crow[C_KP], crow[C_KV], crow[C_KI], crow[C_KQ]
        k_w, ki_w, kd_w = vec(crow, C_KW), vec(crow, C_KIW), vec(crow, C_KDW)
        flat = crow[C_FLAT]
        tau_xy, tau_z, tau_eta = crow[C_TAU_F], crow[C_TAU_F + 1], crow[C_TAU_ETA]
        alpha_f, alpha_t = crow[C_ALPHA_F], crow[C_ALPHA_T]
        ff, fe = vrow[V_FRAC_F], vrow[V_FRAC_ETA]

        pos, vel, omega = vec(srow, S_POS), vec(srow, S_VEL), vec(srow, S_OMEGA)
        quat = (srow[S_QUAT], srow[S_QUAT + 1], srow[S_QUAT + 2], srow[S_QUAT + 3])
        eta = (srow[S_ETA], srow[S_ETA + 1], srow[S_ETA + 2], srow[S_ETA + 3])
        int_p, prev_f, f_rate = vec(srow, S_INT_P), vec(srow, S_PREV_F), vec(srow, S_FRATE)
        int_w, prev_err = vec(srow, S_INT_W), vec(srow, S_PREV_ERR)
        prev_tau, t_rate = vec(srow, S_PREV_TAU), vec(srow, S_TRATE)
        cmd_f, cmd_frate = vec(srow, S_CMD_F), vec(srow, S_CMD_FRATE)
        q0, qv = srow[S_CMD_Q0], vec(srow, S_CMD_QV)
        w_ff, wd_ff = vec(srow, S_CMD_WFF), vec(srow, S_CMD_WDFF)
        u_prev = (srow[S_UCMD], srow[S_UCMD + 1], srow[S_UCMD + 2], srow[S_UCMD + 3])

        sum_sq, max_sq, diverged_at = ZERO, ZERO, -ONE
        step = 0
        for _ in range(position_ticks):
            # position loop (5.9)/(5.18) with the lead (5.14)
            p_ref, v_ref, a_ref, j_ref, s_ref, yaw, yaw_rate, yaw_acc = reference(
                trow, F(step) * dt)
            p_err = sub(pos, p_ref)
            int_p = add(int_p, scale(dt_pos, p_err))
            v_err = sub(vel, v_ref)
            force = scale(m, sub(sub(sub((a_ref[0], a_ref[1], a_ref[2] + G), scale(kv * kp, p_err)),
                                     scale(kp + kv, v_err)), scale(ki, int_p)))
            raw = scale(ONE / dt_pos, sub(force, prev_f))
            f_rate = add(f_rate, scale(alpha_f, sub(raw, f_rate)))
            prev_f = force
            r = rotation_columns(quat)
            f_d = add(force, matvec(r, mul((tau_xy, tau_xy, tau_z), matvec_t(r, f_rate))))
            omega_d, omega_dot_d = flat_rates(a_ref, j_ref, s_ref, yaw, yaw_rate, yaw_acc)
            slot = (step // steps_per_position) % cap_f
            packet = (f_d, f_rate, (yaw, ZERO, ZERO), omega_d, omega_dot_d)
            for k in range(5):
                for i in range(3):
                    f_line[slot, 3 * k + i] = packet[k][i]
            for _ in range(attitudes_per_position):
                # attitude loop (5.15) on the Δ_f-delayed packet
                newer, older = slots(step // steps_per_attitude, nf, attitudes_per_position,
                                     cap_f)
                cmd_f = read3(f_line, newer, older, ff, 0)
                cmd_frate = read3(f_line, newer, older, ff, 3)
                yaw_d = read3(f_line, newer, older, ff, 6)[0]
                q0, qv, w_ff, wd_ff = attitude(cmd_f, yaw_d, read3(f_line, newer, older, ff, 9),
                                               read3(f_line, newer, older, ff, 12), quat)
                for _ in range(mixers_per_attitude):
                    # rate loop (5.8)+(5.10)+(5.12) or (5.19)
                    wff = scale(flat, w_ff)
                    omega_r = sub(wff, scale(kq, qv))
                    rel = sub(omega, wff)
                    qv_rate = scale(HALF, add(scale(q0, rel), cross(qv, rel)))
                    omega_r_dot = sub(scale(flat, sub(wd_ff, cross(omega, w_ff))),
                                      scale(flat * kq, qv_rate))
                    err = sub(omega, omega_r)
                    int_w = add(int_w, scale(dt_mix, err))
                    d_err = scale(ONE / dt_mix, sub(err, prev_err))
                    prev_err = err
                    feedforward = sub(mul(j, omega_r_dot), cross(mul(j, omega), omega_r))
                    torque = sub(sub(sub(scale(flat, feedforward), mul(k_w, err)),
                                     mul(kd_w, d_err)), mul(ki_w, int_w))
                    # mixer (5.20) with the lead (5.17)
                    w, x, y, z = quat
                    body_z = (TWO * (x * z + w * y), TWO * (y * z - w * x),
                              ONE - TWO * (x * x + y * y))
                    t_raw = scale(ONE / dt_mix, sub(torque, prev_tau))
                    t_rate = add(t_rate, scale(alpha_t, sub(t_raw, t_rate)))
                    prev_tau = torque
                    wrench = (dot(cmd_f, body_z) + tau_eta * dot(cmd_frate, body_z),
                              torque[0] + tau_eta * t_rate[0], torque[1] + tau_eta * t_rate[1],
                              torque[2] + tau_eta * t_rate[2])
                    slot = (step // steps_per_mixer) % cap_e
                    for i in range(4):
                        u = (vrow[V_BINV + 4 * i] * wrench[0] + vrow[V_BINV + 4 * i + 1] * wrench[1]
                             + vrow[V_BINV + 4 * i + 2] * wrench[2]
                             + vrow[V_BINV + 4 * i + 3] * wrench[3])
                        u_line[slot, i] = min(max(u, ZERO), vrow[V_ETA_MAX])
                    for _ in range(steps_per_mixer):
                        # Δ_η: u′ switches from the command in effect at the step's start to
                        # the delayed one (at σ inside the step in the exact semantics)
                        newer, older = slots(step, ne, steps_per_mixer, cap_e)
                        u_d = read4(u_line, newer, older, fe)
                        # RK4 (dcjax.model.dynamics.rk4_step), the stages at their own rotor thrusts
                        w0 = rotor_wrench(vrow, motors(vrow, 0, eta, u_prev, u_d))
                        wm = rotor_wrench(vrow, motors(vrow, 1, eta, u_prev, u_d))
                        w1 = rotor_wrench(vrow, motors(vrow, 2, eta, u_prev, u_d))
                        h = HALF * dt
                        a1, q1, o1 = deriv(vrow, vel, quat, omega, w0)
                        p1 = vel
                        v2 = add(vel, scale(h, a1))
                        a2, q2, o2 = deriv(vrow, v2, (quat[0] + h * q1[0], quat[1] + h * q1[1],
                                                      quat[2] + h * q1[2], quat[3] + h * q1[3]),
                                           add(omega, scale(h, o1)), wm)
                        v3 = add(vel, scale(h, a2))
                        a3, q3, o3 = deriv(vrow, v3, (quat[0] + h * q2[0], quat[1] + h * q2[1],
                                                      quat[2] + h * q2[2], quat[3] + h * q2[3]),
                                           add(omega, scale(h, o2)), wm)
                        v4 = add(vel, scale(dt, a3))
                        a4, q4, o4 = deriv(vrow, v4, (quat[0] + dt * q3[0], quat[1] + dt * q3[1],
                                                      quat[2] + dt * q3[2], quat[3] + dt * q3[3]),
                                           add(omega, scale(dt, o3)), w1)
                        c = dt / SIX
                        pos = add(pos, scale(c, add(add(p1, scale(TWO, add(v2, v3))), v4)))
                        vel = add(vel, scale(c, add(add(a1, scale(TWO, add(a2, a3))), a4)))
                        omega = add(omega, scale(c, add(add(o1, scale(TWO, add(o2, o3))), o4)))
                        qn = (quat[0] + (q1[0] + TWO * q2[0] + TWO * q3[0] + q4[0]) * c,
                              quat[1] + (q1[1] + TWO * q2[1] + TWO * q3[1] + q4[1]) * c,
                              quat[2] + (q1[2] + TWO * q2[2] + TWO * q3[2] + q4[2]) * c,
                              quat[3] + (q1[3] + TWO * q2[3] + TWO * q3[3] + q4[3]) * c)
                        n = np.sqrt(qn[0] * qn[0] + qn[1] * qn[1] + qn[2] * qn[2]
                                    + qn[3] * qn[3] + EPS)
                        quat = (qn[0] / n, qn[1] / n, qn[2] / n, qn[3] / n)
                        eta = motors(vrow, 2, eta, u_prev, u_d)
                        u_prev = u_d
                        step += 1
                        # tracking error after every physics step
                        t = F(step) * dt
                        sq = ZERO
                        for i in range(3):
                            e = pos[i] - (trow[T_CENTER + i] + trow[T_AMP + i] * np.sin(
                                trow[T_OMEGA + i] * t + trow[T_PHASE + i]))
                            sq += e * e
                        sum_sq += sq
                        max_sq = max(max_sq, sq)
                        if diverged_at < ZERO and not (sq <= bound_sq):
                            diverged_at = t
        return np.sqrt(sum_sq / F(n_steps)), np.sqrt(max_sq), diverged_at

    @numba.njit(parallel=True, cache=False)
    def simulate(v, c, tr, s, f_line, u_line, nf, ne, loops, dt, bound_sq, out):
        for b in numba.prange(v.shape[0]):
            out[b, 0], out[b, 1], out[b, 2] = rollout(v[b], c[b], tr[b], s[b], f_line[b],
                                                      u_line[b], nf[b], ne[b], loops, dt,
                                                      bound_sq)

    helpers = (add, sub, scale, mul, dot, cross, safe_norm, normalize, vec, rotation_columns,
               matvec, matvec_t, unit_derivatives, sinusoid, axis, reference, flat_rates, attitude, deriv,
               rotor_wrench, lag, motors, read4, read3, slots, rollout)
    return simulate, helpers


def program(dtype):
    """The compiled (simulate, helpers) pair for "float32" or "float64" (built once)."""
    key = np.dtype(dtype).name
    if key not in _PROGRAMS:
        _PROGRAMS[key] = _build(key)
    return _PROGRAMS[key]


def _rows(*parts):
    return np.concatenate([np.asarray(p).reshape(p.shape[0], -1) for p in parts], axis=1)


def pack(vehicles, ctrls, trajs, config):
    """The numba program's arguments for a stacked batch (the initial state from dcjax's setup,
    in the config's dtype). Returns a dict of NumPy arrays and ints (not timed)."""
    import jax

    from dcjax.model.controllers import lead_times, lowpass_gain
    from dcjax.sim.baseline_numpy import batched_setup
    from dcjax.sim.clock import loop_structure

    loops = loop_structure(jax.tree.map(lambda x: x[0], vehicles), config)
    (v, c, t), carry, consts = batched_setup(config)(vehicles, ctrls, trajs)
    tau_f, tau_eta = lead_times(c)
    alpha_f = lowpass_gain(c.force_rate_tau, loops.dt_position)
    alpha_t = lowpass_gain(c.torque_rate_tau, loops.dt_mixer)
    np_ = lambda x: np.asarray(x)  # noqa: E731
    d = v.arm * (math.sqrt(2.0) / 2.0)
    decays = np.stack([np_(x) for stage in consts.decays for x in stage], axis=1)
    vrow = _rows(np_(v.mass)[:, None], v.inertia, np_(v.drag_coeff)[:, None],
                 np_(consts.eta_max)[:, None], np_(d)[:, None], np_(v.kappa)[:, None],
                 consts.alloc_inv, decays, np_(consts.delay_f[1])[:, None],
                 np_(consts.delay_eta[1])[:, None])
    crow = _rows(*(np_(x)[:, None] for x in (c.kp, c.kv, c.ki, c.kq)), c.k_omega, c.ki_omega,
                 c.kd_omega, np_(c.use_flatness)[:, None], tau_f, np_(tau_eta)[:, None],
                 np_(alpha_f)[:, None], np_(alpha_t)[:, None])
    trow = _rows(t.center, t.amplitude, t.omega, t.phase, t.yaw)
    b, p, r, m, cmd = carry.body, carry.position_state, carry.rate_state, carry.mixer_state, \
        carry.command
    srow = _rows(b.pos, b.vel, b.quat, b.omega_b, carry.eta, p.integral, p.prev_force,
                 p.force_rate, r.integral, r.prev_err, m.prev_torque, m.torque_rate,
                 cmd.force_d, cmd.force_rate, np_(cmd.err_q0)[:, None], cmd.err_qv,
                 cmd.omega_ff, cmd.omega_dot_ff, carry.motor_command)
    widths = {"vehicle": (vrow, V_WIDTH), "controller": (crow, C_WIDTH),
              "trajectory": (trow, T_WIDTH), "state": (srow, S_WIDTH)}
    for name, (rows, width) in widths.items():
        if rows.shape[1] != width:     # the row layout above and dcjax's pytrees disagree
            raise RuntimeError(f"numba baseline: the {name} row has {rows.shape[1]} columns, "
                               f"its layout {width}")
    dtype = config.dtype
    f_line = np_(carry.force_line)
    # the packet's ψ_d slot padded to a 3-vector (15 wide), so the write is five 3-vectors
    f_line = np.concatenate([f_line[..., :7], np.zeros(f_line.shape[:2] + (2,)),
                             f_line[..., 7:]], axis=-1)
    return dict(v=vrow.astype(dtype), c=crow.astype(dtype), tr=trow.astype(dtype),
                s=srow.astype(dtype), f_line=f_line.astype(dtype),
                u_line=np_(carry.motor_line).astype(dtype),
                nf=np_(consts.delay_f[0]).astype(np.int64),
                ne=np_(consts.delay_eta[0]).astype(np.int64),
                loops=(loops.steps_per_mixer, loops.mixers_per_attitude,
                       loops.attitudes_per_position, loops.position_ticks),
                dt=np.dtype(dtype).type(config.dt),
                bound_sq=np.dtype(dtype).type(config.divergence_bound**2))


def run(packed, dtype):
    """Fly a packed batch. Returns (rmse, max_err, diverged_at) arrays of the batch."""
    simulate, _ = program(dtype)
    out = np.empty((packed["v"].shape[0], 3), packed["v"].dtype)
    lines = {k: packed[k].copy() for k in ("f_line", "u_line")}   # the run writes them
    simulate(packed["v"], packed["c"], packed["tr"], packed["s"], lines["f_line"],
             lines["u_line"], packed["nf"], packed["ne"], packed["loops"], packed["dt"],
             packed["bound_sq"], out)
    return out[:, 0], out[:, 1], out[:, 2]


def rollout_batch(vehicles, ctrls, trajs, config):
    """Like dcjax.rollout_batch (RK4 only): (rmse, max_err, diverged_at) as NumPy arrays."""
    if config.integrator != "rk4":
        raise ValueError(f"the numba baseline implements RK4 only, got {config.integrator!r}")
    if config.flapping:
        raise ValueError("the numba baseline implements the chapter's plant only: "
                         "SimConfig.flapping (the flapping moment) is not in it")
    return run(pack(vehicles, ctrls, trajs, config), config.dtype)


def rate(packed, dtype, repeats=3):
    """Median rollout-steps/s of `repeats` runs after a warm-up (compilation excluded)."""
    steps_per_mixer, mixers, attitudes, ticks = packed["loops"]
    n = packed["v"].shape[0] * steps_per_mixer * mixers * attitudes * ticks
    run(packed, dtype)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        run(packed, dtype)
        times.append(time.perf_counter() - t0)
    return n / float(np.median(times))
