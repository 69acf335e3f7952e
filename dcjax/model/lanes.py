"""Vectors as "lanes": tuples of scalars, for the one map in the closed loop that XLA's CPU
backend compiled badly in array form.

Under vmap each lane is one contiguous (batch,) array, so the products and sums below become
plain elementwise loops; the same algebra on (batch, 3) arrays goes through slices, `jnp.cross`
and stacks. The flatness map (`dcjax.model.flatness`: nine cross products, two unit-vector
derivatives) costs ~370 ns per rollout and call in array form, a quarter of the closed loop's
time, and ~150 ns in lanes; in lanes the closed loop runs +11 %. The physics step and the
attitude loop measured no gain in lanes (-15 % and x1.06 for the attitude map alone), so they
stay arrays (docs/benchmarks.md).
"""

from __future__ import annotations

import jax.numpy as jnp

from dcjax.model.rotation import NORM_EPS


def lanes(v):
    """The lanes of a 3-vector array (3,)."""
    return v[0], v[1], v[2]


def array(a):
    """The 3-vector array (3,) of lanes."""
    return jnp.stack(a)


def add(*vs):
    """The sum of any number of same-length lanes, in order."""
    return tuple(sum(parts[1:], parts[0]) for parts in zip(*vs))


def sub(a, b):
    return tuple(x - y for x, y in zip(a, b))


def scale(s, a):
    return tuple(s * x for x in a)


def dot(a, b):
    """a · b for lanes of any length, summed in order (as `jnp.sum` of the products)."""
    products = [x * y for x, y in zip(a, b)]
    return sum(products[1:], products[0])


def cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def safe_norm(a):
    """|a| with a finite gradient at a = 0 (`dcjax.model.rotation.safe_norm` in lanes, any length)."""
    return jnp.sqrt(dot(a, a) + NORM_EPS)
