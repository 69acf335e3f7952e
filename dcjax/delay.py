"""Transport delays as fixed-capacity ring buffers that live in the scan carry (SPEC §3).

The capacity is static (it sets the buffer's shape); the delay in ticks is a traced value, so a
vmap over delays never recompiles. Slot `index % capacity` holds the value pushed at tick
`index`; reading at lag d returns the value pushed d ticks ago. A fractional d interpolates
linearly between the two neighbouring taps, with weights w_slot = max(0, 1 - |lag_slot - d|):
exact at whole ticks, continuous and differentiable in d in between, and free of gathers (a
weighted sum over the buffer), which keeps it cheap under vmap.
"""

from __future__ import annotations

import jax.numpy as jnp


def delay_line_prefill(history, capacity: int):
    """A buffer whose slots hold `history[lag]` for lags 0..capacity-1 before tick 0 is pushed.

    Args:
        history: (capacity, width), history[k] = the signal k ticks before time 0 (history[0] is
            overwritten by the first push).
    """
    slots = jnp.arange(capacity)
    lag_of_slot = (-slots) % capacity     # slot s holds the value from tick -lag before index 0
    return history[lag_of_slot]


def delay_line_push(buffer, index, value):
    """Write `value` (width,) as tick `index` (an unbatched int)."""
    return buffer.at[index % buffer.shape[0]].set(value)


def delay_line_read(buffer, index, delay_ticks):
    """The value pushed `delay_ticks` ticks before tick `index` (0 <= delay_ticks <= capacity-1)."""
    capacity = buffer.shape[0]
    lag = ((index - jnp.arange(capacity)) % capacity).astype(buffer.dtype)
    weights = jnp.maximum(0.0, 1.0 - jnp.abs(lag - delay_ticks))
    return weights @ buffer
