"""The sample-based first-order-plus-dead-time actuator of (5.6).

η̇ = -λ_η (η - u′) with u′ the (delayed, held) command. Over a physics step of length h with u′
held, the lag is solved exactly: η(t0 + s) = u′ + e^{-λ_η s}(η(t0) - u′).
"""

from __future__ import annotations

import jax.numpy as jnp


def motor_decay(motor_gain, dt):
    """e^{-λ_η dt}: computed once per rollout, since λ_η is constant along it."""
    return jnp.exp(-motor_gain * dt)


def motor_response(eta, command, decay):
    """Rotor thrusts (N, (4,)) after time s with u′ held, where decay = e^{-λ_η s}."""
    return command + decay * (eta - command)
