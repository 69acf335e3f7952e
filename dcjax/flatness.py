"""Differential flatness: desired attitude R_d, body rates ω_d and ω̇_d from the reference.

The chapter takes these from [1] (Tal & Karaman). We derive them column by column for the
attitude construction of (5.15): ẑ_d = t/|t| with t = p̈_d - g, x_c = (cos ψ, sin ψ, 0),
ŷ_d = normalise(ẑ_d × x_c), x̂_d = ŷ_d × ẑ_d. With the first two time derivatives of every
column, S(ω_d) = R_dᵀ Ṙ_d and S(ω̇_d) = skew(R_dᵀ R̈_d) (R_dᵀR̈_d = S(ω̇) + S(ω)², the square
being symmetric). Tests check these against finite differences of R_d(t).
"""

from __future__ import annotations

import jax.numpy as jnp

from dcjax.rotation import dot, matmul_tn, safe_norm, vee
from dcjax.trajectory import Reference
from dcjax.vehicle import GRAVITY


def unit_vector_derivatives(w, dw, ddw):
    """u = w/|w| and its first two time derivatives, from w and its derivatives (all (3,)).

    With n = |w|: ṅ = u·ẇ, u̇ = (ẇ - u ṅ)/n, n̈ = u̇·ẇ + u·ẅ, ü = (ẅ - 2 u̇ ṅ - u n̈)/n.
    """
    n = safe_norm(w)
    u = w / n
    dn = dot(u, dw)
    du = (dw - u * dn) / n
    ddn = dot(du, dw) + dot(u, ddw)
    ddu = (ddw - 2.0 * du * dn - u * ddn) / n
    return u, du, ddu


def desired_rotation(z_d, yaw):
    """R_d (body -> world) with body z along unit vector z_d and heading yaw (rad), (5.15)."""
    x_c = jnp.stack([jnp.cos(yaw), jnp.sin(yaw), jnp.zeros_like(yaw)])
    y_d = jnp.cross(z_d, x_c)
    y_d = y_d / safe_norm(y_d)
    x_d = jnp.cross(y_d, z_d)
    return jnp.stack([x_d, y_d, z_d], axis=1)


def flat_outputs(ref: Reference):
    """R_d, ω_d (body, rad/s), ω̇_d (body, rad/s²) and mass-normalised thrust |p̈_d - g| (m/s²)."""
    gravity_up = jnp.zeros_like(ref.acc).at[2].set(GRAVITY)
    thrust_dir = ref.acc + gravity_up           # p̈_d - g
    z, dz, ddz = unit_vector_derivatives(thrust_dir, ref.jerk, ref.snap)

    c, s = jnp.cos(ref.yaw), jnp.sin(ref.yaw)
    zero = jnp.zeros_like(c)
    x_c = jnp.stack([c, s, zero])
    x_c_perp = jnp.stack([-s, c, zero])
    dx_c = ref.yaw_rate * x_c_perp
    ddx_c = ref.yaw_acc * x_c_perp - ref.yaw_rate**2 * x_c

    w = jnp.cross(z, x_c)
    dw = jnp.cross(dz, x_c) + jnp.cross(z, dx_c)
    ddw = jnp.cross(ddz, x_c) + 2.0 * jnp.cross(dz, dx_c) + jnp.cross(z, ddx_c)
    y, dy, ddy = unit_vector_derivatives(w, dw, ddw)

    x = jnp.cross(y, z)
    dx = jnp.cross(dy, z) + jnp.cross(y, dz)
    ddx = jnp.cross(ddy, z) + 2.0 * jnp.cross(dy, dz) + jnp.cross(y, ddz)

    r = jnp.stack([x, y, z], axis=1)
    dr = jnp.stack([dx, dy, dz], axis=1)
    ddr = jnp.stack([ddx, ddy, ddz], axis=1)
    omega = vee(matmul_tn(r, dr))
    omega_dot = vee(matmul_tn(r, ddr))   # vee takes the skew part, dropping the symmetric S(ω)²
    return r, omega, omega_dot, safe_norm(thrust_dir)
