"""Small vectors as tuples of scalars ("lanes"), the form the per-step hot loop computes in.

Under `vmap` a (3,) array becomes a (batch, 3) array: every component read is a strided slice,
and every stack, dot or cross product becomes a kernel of its own on XLA's CPU backend (a
profile of the physics step counted 74 kernels per step). A tuple of three scalars becomes
three contiguous (batch,) arrays instead, so the whole computation is elementwise and XLA fuses
it into a few kernels (README "Performance" has the measurements).

`split` and `join` convert at the boundary; the functions below accept lanes (and arrays,
which index the same way) and return lanes.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def split(x) -> tuple:
    """The components of an array along its last axis."""
    return tuple(x[..., i] for i in range(x.shape[-1]))


def join(v):
    """Lanes back to one array (components on the last axis)."""
    return jnp.stack(v, axis=-1)


def split_tree(tree):
    """Every vector leaf of a pytree split into lanes (scalar leaves stay)."""
    return jax.tree.map(lambda x: split(x) if jnp.ndim(x) else x, tree)


def join_tree(tree):
    """The inverse of `split_tree`."""
    return jax.tree.map(lambda x: join(x) if isinstance(x, tuple) else x, tree,
                        is_leaf=lambda x: isinstance(x, tuple))


def add(a, b) -> tuple:
    return tuple(x + y for x, y in zip(a, b))


def sub(a, b) -> tuple:
    return tuple(x - y for x, y in zip(a, b))


def scale(s, a) -> tuple:
    return tuple(s * x for x in a)


def mul(a, b) -> tuple:
    """Componentwise product."""
    return tuple(x * y for x, y in zip(a, b))


def dot(a, b):
    out = a[0] * b[0]
    for x, y in zip(a[1:], b[1:]):
        out = out + x * y
    return out


def cross(a, b) -> tuple:
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def normalize(a, eps=1e-12) -> tuple:
    """a/|a| with the same floor under the norm as `rotation.safe_norm`."""
    n = jnp.sqrt(dot(a, a) + eps)
    return tuple(x / n for x in a)


def quat_multiply(p, q) -> tuple:
    """Hamilton product p ⊗ q (scalar-first)."""
    pw, px, py, pz = p
    qw, qx, qy, qz = q
    return (pw * qw - px * qx - py * qy - pz * qz,
            pw * qx + qw * px + py * qz - pz * qy,
            pw * qy + qw * py + pz * qx - px * qz,
            pw * qz + qw * pz + px * qy - py * qx)


def quat_times_vector(q, v) -> tuple:
    """q ⊗ (0, v): the quaternion product with a pure vector (q̇ = ½ q ⊗ (0, ω))."""
    w, x, y, z = q
    vx, vy, vz = v
    return (-(x * vx + y * vy + z * vz), w * vx + y * vz - z * vy, w * vy + z * vx - x * vz,
            w * vz + x * vy - y * vx)


def body_z_axis(q) -> tuple:
    """Third column of R(q), the body z axis in world coordinates."""
    w, x, y, z = q
    return (2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y))


def rotation_columns(q) -> tuple:
    """The columns of R(q) (body -> world) as three 3-lane vectors."""
    w, x, y, z = q
    return ((1 - 2 * (y * y + z * z), 2 * (x * y + w * z), 2 * (x * z - w * y)),
            (2 * (x * y - w * z), 1 - 2 * (x * x + z * z), 2 * (y * z + w * x)),
            body_z_axis(q))


def matvec(cols, v) -> tuple:
    """M v for M given by its columns."""
    out = scale(v[0], cols[0])
    for c, vi in zip(cols[1:], v[1:]):
        out = add(out, scale(vi, c))
    return out


def matvec_t(cols, v) -> tuple:
    """Mᵀ v for M given by its columns."""
    return tuple(dot(c, v) for c in cols)


def attitude_error(rd_cols, r_cols, eps=1e-12):
    """(q̃0, q̃v) of R̃ = R_dᵀR from both matrices' columns (R̃_ij = r_d,i · r_j); see
    `rotation.attitude_error`."""
    e = [[dot(a, b) for b in r_cols] for a in rd_cols]
    q0 = 0.5 * jnp.sqrt(jnp.maximum(1.0 + e[0][0] + e[1][1] + e[2][2], 0.0) + eps)
    vee = (0.5 * (e[2][1] - e[1][2]), 0.5 * (e[0][2] - e[2][0]), 0.5 * (e[1][0] - e[0][1]))
    return q0, scale(1.0 / (2.0 * q0), vee)
