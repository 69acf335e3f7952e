"""Differential flatness: desired attitude R_d, body rates ω_d and ω̇_d from the reference.

The chapter takes these from [1] (Tal & Karaman). We derive them column by column for the
attitude construction of (5.15): ẑ_d = t/|t| with t = p̈_d - g, x_c = (cos ψ, sin ψ, 0),
ŷ_d = normalise(ẑ_d × x_c), x̂_d = ŷ_d × ẑ_d. With the first two time derivatives of every
column, S(ω_d) = R_dᵀ Ṙ_d and S(ω̇_d) = skew(R_dᵀ R̈_d) (R_dᵀR̈_d = S(ω̇) + S(ω)², the square
being symmetric). Tests check these against finite differences of R_d(t).

The map is written in lanes (`dcjax.model.lanes`, 3-vectors as tuples of scalars): in array form it
cost a quarter of the closed loop's time at the position rate alone (docs/benchmarks.md).
"""

from __future__ import annotations

import jax.numpy as jnp

from dcjax.model.lanes import add, array, cross, dot, lanes, safe_norm, scale, sub
from dcjax.model.rotation import normalize
from dcjax.model.trajectory import Reference
from dcjax.model.vehicle import GRAVITY


def unit_vector_derivatives(w, dw, ddw):
    """u = w/|w| and its first two time derivatives, from w and its derivatives (all lanes).

    With n = |w|: ṅ = u·ẇ, u̇ = (ẇ - u ṅ)/n, n̈ = u̇·ẇ + u·ẅ, ü = (ẅ - 2 u̇ ṅ - u n̈)/n.
    """
    n = safe_norm(w)
    u = tuple(wi / n for wi in w)
    dn = dot(u, dw)
    du = tuple((dwi - ui * dn) / n for dwi, ui in zip(dw, u))
    ddn = dot(du, dw) + dot(u, ddw)
    ddu = tuple((ddwi - 2.0 * dui * dn - ui * ddn) / n for ddwi, dui, ui in zip(ddw, du, u))
    return u, du, ddu


def skew_of_product(cols, dcols):
    """vee(Rᵀ Ṙ) from the columns (lanes) of R = [x y z] and Ṙ = [ẋ ẏ ż]: entry (i, j) of
    Rᵀ Ṙ is col_i · dcol_j, and vee keeps the three antisymmetric pairs."""
    x, y, z = cols
    dx, dy, dz = dcols
    return scale(0.5, (dot(z, dy) - dot(y, dz), dot(x, dz) - dot(z, dx), dot(y, dx) - dot(x, dy)))


def desired_rotation(z_d, yaw):
    """R_d (body -> world) with body z along unit vector z_d and heading yaw (rad), (5.15)."""
    x_c = jnp.stack([jnp.cos(yaw), jnp.sin(yaw), jnp.zeros_like(yaw)])
    y_d = normalize(jnp.cross(z_d, x_c))
    x_d = jnp.cross(y_d, z_d)
    return jnp.stack([x_d, y_d, z_d], axis=1)


def flat_outputs(ref: Reference):
    """R_d, ω_d (body, rad/s), ω̇_d (body, rad/s²) and mass-normalised thrust |p̈_d - g| (m/s²)."""
    acc = lanes(ref.acc)
    thrust_dir = (acc[0], acc[1], acc[2] + GRAVITY)          # p̈_d - g
    z, dz, ddz = unit_vector_derivatives(thrust_dir, lanes(ref.jerk), lanes(ref.snap))

    c, s = jnp.cos(ref.yaw), jnp.sin(ref.yaw)
    zero = jnp.zeros_like(c)
    x_c = (c, s, zero)
    x_c_perp = (-s, c, zero)
    dx_c = scale(ref.yaw_rate, x_c_perp)
    ddx_c = sub(scale(ref.yaw_acc, x_c_perp), scale(ref.yaw_rate**2, x_c))

    w = cross(z, x_c)
    dw = add(cross(dz, x_c), cross(z, dx_c))
    ddw = add(cross(ddz, x_c), scale(2.0, cross(dz, dx_c)), cross(z, ddx_c))
    y, dy, ddy = unit_vector_derivatives(w, dw, ddw)

    x = cross(y, z)
    dx = add(cross(dy, z), cross(y, dz))
    ddx = add(cross(ddy, z), scale(2.0, cross(dy, dz)), cross(y, ddz))

    omega = skew_of_product((x, y, z), (dx, dy, dz))
    omega_dot = skew_of_product((x, y, z), (ddx, ddy, ddz))   # the symmetric S(ω)² drops out
    r = jnp.stack([array(x), array(y), array(z)], axis=1)
    return r, array(omega), array(omega_dot), safe_norm(thrust_dir)
