"""Transport delays as fixed-capacity ring buffers that live in the scan carry (docs/model.md §3).

A delayed signal here is always sample-and-hold: its producer loop pushes one sample per tick,
and a faster consumer loop reads it `delay` of its own ticks late. The buffer stores samples at
the producer's rate (the rate the signal really changes), so it is short and written rarely;
the read maps the consumer's tick back to producer slots. With r consumer ticks per producer
tick, the held signal at consumer tick k is sample floor(k / r); delayed by d = n + f consumer
ticks (n whole, 0 <= f < 1) the read `(n, f)` gives (1 - f)·held(k - n) + f·held(k - n - 1).

Which (n, f) a rollout reads with is the delay semantics (`dcjax.sim.clock`): `arrival_ticks` is
the exact arrival at a sampling consumer (f = 0, n rounded up), `split_delay` the linear
interpolation between taps, and the motors' sub-step switch reads both neighbouring taps whole
(`dcjax.sim.closed_loop`).

The capacity is static (it sets the buffer's shape); the delay is traced, so a vmap over delays
never recompiles. The read is a weighted sum over the slots, written elementwise (a select per
slot, then a sum over slots) so that XLA fuses it with its neighbours: under vmap on XLA's CPU
backend this measured +22 % on the whole closed loop against the same sum as a one-hot `@`
(a batched dot, one kernel of its own) and +7–11 % against a gather of the two taps
(docs/benchmarks.md).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

# A delay within this many ticks of a whole number of ticks is that whole number: float32
# holds Δ/T to ~1e-7 relative, so 2 ms / 1 ms may come out as 1.9999999 or 2.0000002.
TICK_TOL = 1e-4


def split_delay(delay_ticks):
    """(n, f): whole and fractional consumer ticks of a delay (computed once per rollout).

    A delay just below a whole tick (within TICK_TOL, e.g. float32's 1.9999999 for 2 ms / 1 ms)
    counts as that tick with a tiny negative f, so round-off never picks the wrong tap, and f
    stays differentiable in the delay everywhere (no snapping to zero).
    """
    whole = jnp.floor(delay_ticks + TICK_TOL)
    return whole.astype(jnp.int32), delay_ticks - whole


def arrival_ticks(delay_ticks):
    """(n, 0) with n = ceil(delay): a sampling consumer uses a packet from its first tick at or
    after the arrival t + Δ, i.e. the delay rounded up to whole consumer ticks."""
    whole = jnp.ceil(delay_ticks - TICK_TOL)
    return whole.astype(jnp.int32), jnp.zeros_like(delay_ticks)


def delay_line_prefill(history, capacity: int):
    """A buffer whose slots hold `history[lag]` for producer lags 0..capacity-1 before tick 0.

    Args:
        history: (capacity, width), history[k] = the sample k producer ticks before time 0
            (history[0] is overwritten by the first push).
    """
    slots = jnp.arange(capacity)
    return history[(-slots) % capacity]


def delay_line_push(buffer, producer_tick, value):
    """Write `value` (width,) as the sample of producer tick `producer_tick` (unbatched int)."""
    return buffer.at[producer_tick % buffer.shape[0]].set(value)


def delay_line_read(buffer, consumer_tick, delay, ticks_per_slot: int = 1):
    """The held signal `delay` = (n, f) consumer ticks before `consumer_tick` (see module doc).

    Valid for n + f <= clock.max_delay_ticks(capacity, ticks_per_slot).
    """
    whole, frac = delay
    capacity = buffer.shape[0]
    newer = ((consumer_tick - whole) // ticks_per_slot) % capacity
    older = ((consumer_tick - whole - 1) // ticks_per_slot) % capacity
    slots = jnp.arange(capacity)[:, None]
    weights = jnp.where(slots == newer, 1.0 - frac, 0.0) + jnp.where(slots == older, frac, 0.0)
    return jnp.sum(weights.astype(buffer.dtype) * buffer, axis=0)


@functools.partial(jax.custom_jvp, nondiff_argnums=(3,))
def arrival_read(buffer, consumer_tick, delay_ticks, ticks_per_slot: int = 1):
    """A sampling consumer's read of a delay of `delay_ticks` (float) consumer ticks: the
    packet from its first tick at or after the arrival (`arrival_ticks`), exactly.

    That value is piecewise constant in the delay, so its own derivative is 0 almost
    everywhere; its derivative here is instead the interpolating read's (`split_delay`) at the
    same delay: the difference of the two taps around it per tick. So a gradient in Δ_f says
    which way the error moves while the rollout stays exact (at whole ticks, where the two reads
    agree, it is the interpolating rollout's derivative from above).
    """
    return delay_line_read(buffer, consumer_tick, arrival_ticks(delay_ticks), ticks_per_slot)


@arrival_read.defjvp
def _arrival_read_jvp(ticks_per_slot, primals, tangents):
    buffer, consumer_tick, delay_ticks = primals
    d_buffer, _, d_delay = tangents
    exact = arrival_ticks(delay_ticks)
    value = delay_line_read(buffer, consumer_tick, exact, ticks_per_slot)
    whole, _ = split_delay(delay_ticks)
    zero = jnp.zeros_like(delay_ticks)
    newer = delay_line_read(buffer, consumer_tick, (whole, zero), ticks_per_slot)
    older = delay_line_read(buffer, consumer_tick, (whole + 1, zero), ticks_per_slot)
    slope = older - newer                     # d/df of (1 - f)·newer + f·older
    return value, (delay_line_read(d_buffer, consumer_tick, exact, ticks_per_slot)
                   + slope * jnp.asarray(d_delay, buffer.dtype))
