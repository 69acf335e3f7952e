"""The sample-based first-order-plus-dead-time actuator of (5.6).

η̇ = -λ_η (η - u′) with u′ the (delayed, held) command. Over a physics step of length h with u′
held, the lag is solved exactly: η(t0 + s) = u′ + e^{-λ_η s}(η(t0) - u′).

A command that arrives inside a step (Δ_η not a whole number of steps, the default "exact"
semantics) switches u′ from `u_start` to `u_end` at the offset σ ∈ [0, h): the lag is solved
exactly on both pieces, η(t0 + s) = u_end + e^{-λ(s-σ)⁺}(u_start + e^{-λ min(s,σ)}(η0 - u_start)
- u_end). With σ = 0 (or u_start = u_end) this is the held case above. σ is constant along a
rollout (Δ_η is), so both decays are computed once per RK4 stage time.
"""

from __future__ import annotations

import jax.numpy as jnp


def motor_decay(motor_gain, dt):
    """e^{-λ_η dt}: computed once per rollout, since λ_η is constant along it."""
    return jnp.exp(-motor_gain * dt)


def switch_decays(motor_gain, s, switch_at):
    """(e^{-λ min(s,σ)}, e^{-λ (s-σ)⁺}) for a stage at offset s (s) and a switch at σ (s)."""
    return (motor_decay(motor_gain, jnp.minimum(s, switch_at)),
            motor_decay(motor_gain, jnp.maximum(s - switch_at, 0.0)))


def motor_response(eta, command, decay):
    """Rotor thrusts (N, (4,)) after time s with u′ held, where decay = e^{-λ_η s}."""
    return command + decay * (eta - command)


def switched_motor_response(eta, u_start, u_end, decays):
    """Rotor thrusts (N, (4,)) at a stage whose `decays` come from `switch_decays`: u′ is
    u_start until the switch and u_end after it, each piece solved exactly."""
    before, after = decays
    return motor_response(motor_response(eta, u_start, before), u_end, after)
