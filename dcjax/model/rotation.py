"""Small SO(3) helpers. Quaternions are scalar-first, q = (w, x, y, z), and rotate body -> world."""

from __future__ import annotations

import jax.numpy as jnp

# Floor under norms that are divided by, so a zero vector gives a finite value and gradient.
NORM_EPS = 1e-12


# Small-vector algebra on arrays in one place, so its lowering is chosen (and measured) once.
# Under vmap on XLA's CPU backend `@` becomes a batched dot, run as one tiny matrix product per
# rollout; in the forward-mode gradient its four tangents make it (batch, 4, 4) products, and
# the mixer's B⁻¹ @ w alone took 16 % of the gradient's time. The matrix-vector products are
# therefore a multiply and a sum, which fuse with their neighbours: the gradient +30-50 %, the
# forward rate no slower (docs/benchmarks.md). `dot` and `matmul_tn` stay dots:
# as sums or written out they slowed the gradient by 7-37 %. The flatness map computes in lanes
# instead (`dcjax.model.lanes`).
def dot(a, b):
    """a · b over the last axis."""
    return jnp.dot(a, b)


def matvec(m, x):
    """m @ x for a small matrix m (n, k) and vector x (k,)."""
    return jnp.sum(m * x, axis=-1)


def matvec_t(m, x):
    """mᵀ @ x for a small matrix m (k, n) and vector x (k,)."""
    return jnp.sum(m * x[:, None], axis=0)


def matmul_tn(a, b):
    """aᵀ @ b for small matrices a (k, n), b (k, m)."""
    return a.T @ b


def hat(a):
    """S(a): the skew matrix with S(a) b = a x b. a: (3,)."""
    zero = jnp.zeros_like(a[0])
    return jnp.stack([
        jnp.stack([zero, -a[2], a[1]]),
        jnp.stack([a[2], zero, -a[0]]),
        jnp.stack([-a[1], a[0], zero]),
    ])


def vee(m):
    """Inverse of hat for the skew part of a 3x3 matrix: vee(S(a)) = a."""
    return 0.5 * jnp.stack([m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1]])


def safe_norm(a):
    """|a| with a finite gradient at a = 0."""
    return jnp.sqrt(jnp.sum(a * a) + NORM_EPS)


def normalize(a):
    return a / safe_norm(a)


def quat_multiply(p, q):
    """Hamilton product p ⊗ q (scalar-first)."""
    pw, pv = p[0], p[1:]
    qw, qv = q[0], q[1:]
    w = pw * qw - dot(pv, qv)
    v = pw * qv + qw * pv + jnp.cross(pv, qv)
    return jnp.concatenate([w[None], v])


def quat_to_rotation(q):
    """Rotation matrix (body -> world) of a unit quaternion."""
    w, x, y, z = q
    return jnp.stack([
        jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)]),
        jnp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)]),
        jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]),
    ])


def body_z_axis(q):
    """Third column of R(q): the body z axis in world coordinates, without forming R."""
    w, x, y, z = q
    return jnp.stack([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)])


def rotation_to_quat(r):
    """Unit quaternion with w >= 0 from a rotation matrix (Shepperd's method, branch-free).

    All four candidate formulas are evaluated and the best-conditioned one selected, so the
    function is vmappable and differentiable away from the measure-zero switching points.
    """
    tr = r[0, 0] + r[1, 1] + r[2, 2]
    cands = jnp.stack([
        jnp.stack([1 + tr, r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]]),
        jnp.stack([r[2, 1] - r[1, 2], 1 + 2 * r[0, 0] - tr, r[0, 1] + r[1, 0], r[0, 2] + r[2, 0]]),
        jnp.stack([r[0, 2] - r[2, 0], r[0, 1] + r[1, 0], 1 + 2 * r[1, 1] - tr, r[1, 2] + r[2, 1]]),
        jnp.stack([r[1, 0] - r[0, 1], r[0, 2] + r[2, 0], r[1, 2] + r[2, 1], 1 + 2 * r[2, 2] - tr]),
    ])
    best = jnp.argmax(jnp.stack([tr, r[0, 0], r[1, 1], r[2, 2]]))
    q = normalize(cands[best])
    return jnp.where(q[0] < 0, -q, q)


def attitude_error(r_d, r):
    """Error quaternion (q̃0, q̃v) of R̃ = R_dᵀ R with q̃0 >= 0.

    Uses q̃0 = sqrt(1 + tr R̃)/2 and vee(R̃ - R̃ᵀ)/2 = 2 q̃0 q̃v, which is branch-free and exact
    for every error below 180 degrees (where q̃0 = 0 and the error axis is undefined anyway).
    """
    r_err = matmul_tn(r_d, r)
    tr = r_err[0, 0] + r_err[1, 1] + r_err[2, 2]
    q0 = 0.5 * jnp.sqrt(jnp.maximum(1.0 + tr, 0.0) + NORM_EPS)
    qv = vee(r_err) / (2.0 * q0)
    return r_err, q0, qv
