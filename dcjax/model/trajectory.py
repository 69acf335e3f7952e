"""Reference trajectories with analytic derivatives to snap (docs/model.md §5).

Every trajectory is a sum of one sinusoid per axis, p_d(t) = c + A sin(ω t + φ), plus a yaw
sinusoid. Hover, the horizontal circle and the figure-∞ are all this one pytree structure, so a
batch mixing them vmaps in one compiled program. The k-th derivative of A sin(ωt + φ) is
A ω^k sin(ωt + φ + kπ/2), exact at any order.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from dcjax.errors import check_finite, check_nonnegative, check_positive, check_shape


@dataclasses.dataclass(frozen=True)
class Trajectory:
    """p_d(t) = center + amplitude·sin(omega·t + phase) per axis; ψ_d likewise (a pytree).

    Attributes:
        center: m, (3,) world frame.
        amplitude: m, (3,).
        omega: rad/s, (3,).
        phase: rad, (3,).
        yaw: (offset, amplitude, omega, phase) of ψ_d(t) = offset + amplitude·sin(omega·t + phase),
            rad, rad, rad/s, rad; shape (4,).
    """

    center: jax.Array
    amplitude: jax.Array
    omega: jax.Array
    phase: jax.Array
    yaw: jax.Array


jax.tree_util.register_dataclass(
    Trajectory, data_fields=["center", "amplitude", "omega", "phase", "yaw"], meta_fields=[]
)


@dataclasses.dataclass(frozen=True)
class Reference:
    """The reference at one instant: position and its first four derivatives, yaw and two."""

    pos: jax.Array
    vel: jax.Array
    acc: jax.Array
    jerk: jax.Array
    snap: jax.Array
    yaw: jax.Array
    yaw_rate: jax.Array
    yaw_acc: jax.Array


jax.tree_util.register_dataclass(
    Reference,
    data_fields=["pos", "vel", "acc", "jerk", "snap", "yaw", "yaw_rate", "yaw_acc"],
    meta_fields=[],
)


def make_trajectory(*, center, amplitude, omega, phase, yaw=(0.0, 0.0, 0.0, 0.0),
                    dtype=jnp.float32) -> Trajectory:
    """A validated `Trajectory` (its attributes say each leaf's meaning and units).

    Args:
        center: m, (3,).
        amplitude: m, (3,).
        omega: rad/s, (3,), each ≥ 0.
        phase: rad, (3,).
        yaw: (offset, amplitude, omega, phase) of ψ_d(t), (4,).
        dtype: the leaves' dtype.

    Returns:
        The `Trajectory`.

    Raises:
        DcjaxError: naming the argument, its shape or value and what is allowed.
    """
    center = check_shape("center", center, (3,))
    amplitude = check_shape("amplitude", amplitude, (3,))
    omega = check_shape("omega", omega, (3,))
    check_nonnegative("omega", omega, "rad/s")
    phase = check_shape("phase", phase, (3,))
    yaw = check_shape("yaw", yaw, (4,))
    as_arr = lambda x: jnp.asarray(x, dtype=dtype)  # noqa: E731
    return Trajectory(center=as_arr(center), amplitude=as_arr(amplitude), omega=as_arr(omega),
                      phase=as_arr(phase), yaw=as_arr(yaw))


def hover(position=(0.0, 0.0, 1.0), yaw=0.0, dtype=jnp.float32) -> Trajectory:
    """Hold a point with a fixed yaw.

    Args:
        position: the point, m, world frame.
        yaw: ψ_d, rad.
        dtype: the leaves' dtype.

    Returns:
        The `Trajectory`.
    """
    return make_trajectory(center=position, amplitude=(0.0, 0.0, 0.0), omega=(0.0, 0.0, 0.0),
                           phase=(0.0, 0.0, 0.0), yaw=(check_finite("yaw", yaw), 0.0, 0.0, 0.0),
                           dtype=dtype)


def circle_leaves(radius, period, altitude) -> dict:
    """Leaves of horizontal circles (NumPy, broadcast over any batch shape of the inputs).

    p_d = (r cos ωt, r sin ωt, z0): starts at (r, 0, z0) flying counter-clockwise; yaw 0.
    """
    radius, period, altitude = np.broadcast_arrays(*(np.asarray(x, np.float64)
                                                     for x in (radius, period, altitude)))
    w = 2.0 * np.pi / period
    zero, one = np.zeros_like(w), np.ones_like(w)
    return dict(center=np.stack([zero, zero, altitude], -1),
                amplitude=np.stack([radius, radius, zero], -1), omega=np.stack([w, w, zero], -1),
                phase=np.stack([one * (np.pi / 2), zero, zero], -1),
                yaw=np.stack([zero, zero, zero, zero], -1))


def figure_eight_leaves(width, height, period, altitude) -> dict:
    """Leaves of figure-∞ paths p_d = (A sin ωt, 0, z0 + B sin 2ωt) (NumPy, broadcast)."""
    width, height, period, altitude = np.broadcast_arrays(
        *(np.asarray(x, np.float64) for x in (width, height, period, altitude)))
    w = 2.0 * np.pi / period
    zero = np.zeros_like(w)
    return dict(center=np.stack([zero, zero, altitude], -1),
                amplitude=np.stack([width, zero, height], -1),
                omega=np.stack([w, zero, 2.0 * w], -1), phase=np.stack([zero, zero, zero], -1),
                yaw=np.stack([zero, zero, zero, zero], -1))


# The docs/model.md §5 paths, flown by both vehicles.
SPEC_PATHS = {"circle": dict(radius=1.0, period=2.6, altitude=1.0),
              "figure8": dict(width=1.0, height=0.35, period=4.2, altitude=1.0)}


def family_leaves(family: str, size_scale=1.0, speed_scale=1.0, **overrides) -> dict:
    """Leaves of a standard path family ("circle" or "figure8"), overrides (radius, width, height,
    period, altitude) applied, amplitudes × size_scale, period / speed_scale (NumPy, broadcast
    over any batch shape of the inputs)."""
    kw = {**SPEC_PATHS[family], **overrides}
    period = np.asarray(kw["period"], np.float64) / speed_scale
    if family == "circle":
        return circle_leaves(np.asarray(kw["radius"]) * size_scale, period, kw["altitude"])
    return figure_eight_leaves(np.asarray(kw["width"]) * size_scale,
                               np.asarray(kw["height"]) * size_scale, period, kw["altitude"])


def circle(radius=1.0, period=2.6, altitude=1.0, dtype=jnp.float32) -> Trajectory:
    """Horizontal circle at constant altitude (constant thrust): p_d = (r cos ωt, r sin ωt, z0),
    from (r, 0, z0), counter-clockwise.

    Args:
        radius: r, m.
        period: 2π/ω, s.
        altitude: z0, m.
        dtype: the leaves' dtype.

    Returns:
        The `Trajectory`.
    """
    check_positive("radius", radius, "m")
    check_positive("period", period, "s")
    check_finite("altitude", altitude)
    return make_trajectory(**circle_leaves(radius, period, altitude), dtype=dtype)


def figure_eight(width=1.0, height=0.35, period=4.2, altitude=1.0, dtype=jnp.float32) -> Trajectory:
    """Figure-∞ with a vertical lobe: p_d = (A sin ωt, 0, z0 + B sin 2ωt) (thrust varies).

    Args:
        width: A, m.
        height: B, m.
        period: 2π/ω, s.
        altitude: z0, m.
        dtype: the leaves' dtype.

    Returns:
        The `Trajectory`.
    """
    check_positive("width", width, "m")
    check_nonnegative("height", height, "m")
    check_positive("period", period, "s")
    check_finite("altitude", altitude)
    return make_trajectory(**figure_eight_leaves(width, height, period, altitude), dtype=dtype)


def spec_path(family: str, dtype=jnp.float32) -> Trajectory:
    """The docs/model.md §5 path of `family` ("circle" or "figure8"), flown by both vehicles."""
    return make_trajectory(**family_leaves(family), dtype=dtype)


def _sinusoid_derivatives(amplitude, omega, phase, t, orders: int):
    """A ω^k sin(ωt + φ + kπ/2) for k < orders: sin(x + kπ/2) cycles through sin, cos, -sin,
    -cos, so one sin and one cos serve every order (the position loop's main cost)."""
    x = omega * t + phase
    s, c = jnp.sin(x), jnp.cos(x)
    cycle = (s, c, -s, -c)
    return [amplitude * omega**k * cycle[k % 4] for k in range(orders)]


@dataclasses.dataclass(frozen=True)
class SetpointTrack:
    """A logged setpoint, held from each sample to the next as the firmware holds a setpoint
    until the next one arrives, and the state the vehicle was in when it began (a pytree).

    Attributes:
        times: s from the rollout's start, increasing, (N,).
        pos: m, world, (N, 3).
        yaw: rad, (N,).
        start_pos: m at t = 0, world, (3,).
        start_vel: m/s at t = 0, world, (3,).
        start_quat: (w, x, y, z) at t = 0, (4,).
        start_omega: body rates at t = 0, rad/s, (3,).
        stop: s, the flight's end: a rollout's tracking metrics count only t <= stop (a batch of
            flights of different lengths runs for the longest).
        start_position_integral: the firmware controller's position integrals at t = 0 (m·s,
            (3,): body-yaw frame for `crazyflie_pid`, world for `crazyflie_mellinger`), as the
            logged flight held them; the firmware controllers start from them (the PID's
            velocity integrators at the plant's hover); the chapter's controllers ignore them.
        estimate_error: what a firmware controller's position loop sees added to the position and
            velocity at each sample (m, m/s, world, (N, 6)), held: the logged onboard
            estimate's error, so that the loop flies on the estimate the vehicle flew on (zeros:
            on the state itself); the chapter's controllers ignore it.
        feedforward: the setpoint's velocity and acceleration at each sample (m/s, m/s², world,
            (N, 6)), held, as a full-state setpoint carries them; None: an absolute-position
            setpoint, which carries none.
    """

    times: jax.Array
    pos: jax.Array
    yaw: jax.Array
    start_pos: jax.Array
    start_vel: jax.Array
    start_quat: jax.Array
    start_omega: jax.Array
    stop: jax.Array
    start_position_integral: jax.Array
    estimate_error: jax.Array
    feedforward: jax.Array | None = None


jax.tree_util.register_dataclass(
    SetpointTrack, data_fields=[f.name for f in dataclasses.fields(SetpointTrack)],
    meta_fields=[])


HELD_TOL_S = 1e-9     # a sample stamped within a nanosecond after t is already in effect


def held_index(track: SetpointTrack, t):
    """The sample in effect at t: the last with times <= t (within HELD_TOL_S, so that the
    rounding of a log's time stamps cannot move a sample to the next loop tick; the first
    before it)."""
    i = jnp.searchsorted(track.times, t + HELD_TOL_S, side="right") - 1
    return jnp.clip(i, 0, track.times.shape[0] - 1)


def evaluate(traj: Trajectory | SetpointTrack, t) -> Reference:
    """The reference and its derivatives at time t (s, scalar); a held setpoint has none but
    its feed-forward velocity and acceleration, when it carries them."""
    if isinstance(traj, SetpointTrack):
        i = held_index(traj, t)
        zero = jnp.zeros_like(traj.pos[i])
        yaw0 = jnp.zeros_like(traj.yaw[i])
        vel, acc = ((zero, zero) if traj.feedforward is None
                    else (traj.feedforward[i, :3], traj.feedforward[i, 3:]))
        return Reference(pos=traj.pos[i], vel=vel, acc=acc, jerk=zero, snap=zero,
                         yaw=traj.yaw[i], yaw_rate=yaw0, yaw_acc=yaw0)
    d = _sinusoid_derivatives(traj.amplitude, traj.omega, traj.phase, t, 5)
    yo, ya, yw, yp = traj.yaw[0], traj.yaw[1], traj.yaw[2], traj.yaw[3]
    y = _sinusoid_derivatives(ya, yw, yp, t, 3)
    return Reference(pos=traj.center + d[0], vel=d[1], acc=d[2], jerk=d[3], snap=d[4],
                     yaw=yo + y[0], yaw_rate=y[1], yaw_acc=y[2])


def position(traj: Trajectory | SetpointTrack, t):
    """p_d(t) alone, m (3,): the cheap evaluation the metric needs every physics step."""
    if isinstance(traj, SetpointTrack):
        return traj.pos[held_index(traj, t)]
    return traj.center + traj.amplitude * jnp.sin(traj.omega * t + traj.phase)


def peak_thrust_to_weight(traj: Trajectory, duration: float, samples: int = 4001) -> float:
    """max_t |p̈_d - g| / |g| over [0, duration], sampled (NumPy, for validation at the boundary)."""
    from dcjax.model.vehicle import GRAVITY

    t = np.linspace(0.0, float(duration), samples)[:, None]
    a = -np.asarray(traj.amplitude) * np.asarray(traj.omega) ** 2 * np.sin(
        np.asarray(traj.omega) * t + np.asarray(traj.phase))
    a[:, 2] += GRAVITY
    return float(np.max(np.linalg.norm(a, axis=1)) / GRAVITY)
