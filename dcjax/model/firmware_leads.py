"""The chapter's two compensations as optional stages of the Crazyflie firmware's controllers
(docs/model.md §4d). Both are off at a lead of 0, and then the controller is the firmware's.

- Position lead, as (5.14): the position loop's measured state predicted forward by the lead
  τ_f, p̂ = p + τ_f v and v̂ = v + τ_f (v − v_prev)/T_pos (the backward difference at the loop's
  rate, the chapter's one-step prediction), before the position controller reads them. A
  firmware change would do the same to the state estimate the position controller is handed
  (position_controller_pid.c's positionController, controller_mellinger.c's use of
  state->position and state->velocity), keeping last tick's velocity.
- Mixer lead, as (5.17): each motor's thrust request in counts (the legacy mix, before the
  battery compensation and the cap) predicted forward by the lead τ_η,
  c + τ_η ċ, with ċ the backward difference at the mixer rate low-passed with time constant
  τ_c (the chapter low-passes the torque rate with T_pos/2, for the same reason: commands held at
  the position rate make the raw difference a pulse train). A firmware change would do the same
  to motorThrustUncapped in power_distribution_quadrotor.c, keeping last tick's request and the
  filtered rate.

A count is a thrust request (count/65536·60 g, motors.c), so the mixer lead predicts the
rotor thrusts, as (5.17) does.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from dcjax.model.controllers import lowpass_gain


@dataclasses.dataclass(frozen=True)
class MixerLeadState:
    """The previous thrust requests (counts, M1..M4) and their filtered rate (counts/s)."""

    prev_counts: jax.Array
    counts_rate: jax.Array


jax.tree_util.register_dataclass(MixerLeadState, data_fields=["prev_counts", "counts_rate"],
                                 meta_fields=[])


def led_measurement(pos, vel, prev_vel, lead, dt_pos):
    """(5.14) on the measured state: (p + τ_f v, v + τ_f (v − v_prev)/T_pos)."""
    return pos + lead * vel, vel + lead * (vel - prev_vel) / dt_pos


def led_counts(counts, state: MixerLeadState, lead, rate_tau, dt_mix):
    """(5.17) on the thrust requests: c + τ_η ċ, ċ the low-passed backward difference. Returns
    (led counts, new state)."""
    raw = (counts - state.prev_counts) / dt_mix
    rate = state.counts_rate + lowpass_gain(rate_tau, dt_mix) * (raw - state.counts_rate)
    return counts + lead * rate, MixerLeadState(prev_counts=counts, counts_rate=rate)


def steady_mixer_lead(counts) -> MixerLeadState:
    """The mixer lead's memory in a steady flight at `counts` (no rate)."""
    return MixerLeadState(prev_counts=counts, counts_rate=jnp.zeros_like(counts))
