"""The chapter's compensation as stages of the firmware controllers: each against hand-computed
values, and at a lead of 0 the controllers unchanged, byte for byte."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dcjax.errors import DcjaxError
from dcjax.model import firmware_leads
from dcjax.model.crazyflie_mellinger import crazyflie_mellinger
from dcjax.model.crazyflie_pid import crazyflie_pid, with_parameters
from dcjax.model.firmware_leads import MixerLeadState, led_counts, led_measurement
from dcjax.model.trajectory import circle
from dcjax.model.vehicle import crazyflie
from dcjax.sim import closed_loop
from dcjax.sim.clock import SimConfig, capacities_for_all
from dcjax.sim.validation import validate_firmware_controller

F64 = jnp.float64


def test_the_position_lead_predicts_the_measured_state_forward():
    """p + τ v and v + τ (v − v_prev)/T, by hand: τ = 0.05 s, T = 0.01 s."""
    pos, vel, prev = np.array([1.0, -2.0, 0.5]), np.array([0.4, 0.0, -1.0]), np.array(
        [0.3, 0.1, -1.0])
    p, v = led_measurement(pos, vel, prev, 0.05, 0.01)
    np.testing.assert_allclose(p, [1.02, -2.0, 0.45], rtol=0, atol=1e-15)
    np.testing.assert_allclose(v, [0.4 + 0.05 * 10.0, 0.0 - 0.05 * 10.0, -1.0], atol=1e-12)


def test_the_mixer_lead_predicts_the_thrust_requests_forward():
    """c + τ ċ with ċ low-passed: from a steady 1000 counts, a step to 1200 at dt = 2 ms;
    unfiltered (τ_c = 0) ċ = 1e5 counts/s; with τ_c = 5 ms, ċ = (1 − e^(−0.4))·1e5."""
    state = MixerLeadState(prev_counts=jnp.full(4, 1000.0, F64), counts_rate=jnp.zeros(4, F64))
    counts = jnp.array([1200.0, 1000.0, 1000.0, 800.0], F64)
    raw_rate = np.array([1e5, 0.0, 0.0, -1e5])
    led, new = led_counts(counts, state, 0.03, 0.0, 0.002)
    np.testing.assert_allclose(led, np.asarray(counts) + 0.03 * raw_rate, rtol=1e-12)
    np.testing.assert_array_equal(new.prev_counts, counts)
    led, new = led_counts(counts, state, 0.03, 0.005, 0.002)
    rate = (1.0 - np.exp(-0.4)) * raw_rate
    np.testing.assert_allclose(new.counts_rate, rate, rtol=1e-12)
    np.testing.assert_allclose(led, np.asarray(counts) + 0.03 * rate, rtol=1e-12)


def _fly(ctrl):
    with jax.enable_x64(True):
        v = crazyflie(F64)
        traj = circle(radius=0.5, period=4.0, dtype=F64)
        config = capacities_for_all([v], SimConfig(duration=2.0, dtype="float64"))
        _, trace = jax.jit(closed_loop.rollout_trace, static_argnames="config")(
            v, ctrl, traj, config=config)
        return {k: np.asarray(getattr(trace, k)) for k in ("pos", "quat", "eta", "u")}


@pytest.mark.parametrize("make", [crazyflie_pid, crazyflie_mellinger])
def test_at_zero_lead_the_firmware_controller_is_unchanged_byte_for_byte(make, monkeypatch):
    """Leads of 0 fly the same bytes as the controller with both stages cut out of the loop
    (replaced by the identity); a lead of 10 ms flies something else."""
    with jax.enable_x64(True):
        ctrl = make(F64)
    with_stages = _fly(ctrl)
    monkeypatch.setattr(closed_loop, "led_measurement", lambda p, v, prev, lead, dt: (p, v))
    monkeypatch.setattr(closed_loop, "led_counts",
                        lambda counts, state, lead, tau, dt: (counts, state))
    without = _fly(ctrl)
    for key in with_stages:
        assert with_stages[key].tobytes() == without[key].tobytes(), key
    monkeypatch.undo()
    for field in ("position_lead", "mixer_lead"):
        led = _fly(dataclasses.replace(ctrl, **{field: jnp.asarray(0.01, F64)}))
        assert not np.array_equal(led["u"], with_stages["u"]), field


def test_the_leads_are_firmware_parameters_and_bounded():
    """delayComp.posLead / mixLead / mixRateTau set the stages; a lead outside [0, 0.5] s or a
    negative time constant is refused with its name."""
    with jax.enable_x64(True):
        ctrl = with_parameters(crazyflie_pid(F64), {"delayComp.posLead": 0.02,
                                                    "delayComp.mixLead": 0.01,
                                                    "delayComp.mixRateTau": 0.004})
        assert (float(ctrl.position_lead), float(ctrl.mixer_lead),
                float(ctrl.mixer_lead_tau)) == (0.02, 0.01, 0.004)
        mel = with_parameters(crazyflie_mellinger(F64), {"delayComp.mixLead": 0.01})
        assert float(mel.mixer_lead) == 0.01
        for field, value, message in (("position_lead", -0.01, "position_lead must be >= 0"),
                                      ("mixer_lead", 0.6, r"mixer_lead = 0.6 s"),
                                      ("mixer_lead_tau", -1.0, "mixer_lead_tau must be >= 0")):
            bad = dataclasses.replace(ctrl, **{field: jnp.asarray(value, F64)})
            with pytest.raises(DcjaxError, match=message):
                validate_firmware_controller(bad, 100.0)


def test_the_stages_module_names_the_firmware_change():
    """The module says what a firmware change would do, for both stages."""
    doc = firmware_leads.__doc__
    assert "positionController" in doc and "motorThrustUncapped" in doc
