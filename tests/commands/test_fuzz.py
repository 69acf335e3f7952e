"""Small sweep and tune configs, fuzzed on 1 and 2 devices: only DcjaxError, rows equal single
rollouts."""

import json
import os
import tomllib
import warnings

import jax
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import dcjax
from dcjax import DcjaxError
from dcjax.commands.sweep import parse_sweep, run_sweep
from dcjax.commands.tune import make_loss, parse_tune
from dcjax.model.controllers import controller
from dcjax.sim import runner

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
# A batch padded for the devices runs the same float32 program per row as a single rollout,
# but XLA fuses a batched program differently: measured up to 1.7e-5 relative (0.2 s rollouts,
# 1 mm RMSE), as in test_sweep.SWEEP_RTOL.
BATCH_RTOL = 1e-4
# ... and an absolute floor for the tiniest errors: 1e-7 m, measured 2.7e-8 m at 0.2 mm RMSE.
BATCH_ATOL = 1e-7
SHORT = 0.2       # s: rollouts in the runner and fuzz tests (10 position ticks of the Aero)



def test_the_small_sweep_that_crashed_runs_on_two_devices(tmp_path):
    """3 rollouts on 2 devices: a batch the device count does not divide (once an
    IndivisibleError before the runner padded batches)."""
    raw = tomllib.loads("""
name = "small"
vehicles = ["crazyflie"]
controllers = ["comb_dc"]
trajectories = ["figure8"]
duration = 2.0
[grid]
position_delay = [0.0, 0.01, 0.02]
""")
    assert len(jax.local_devices()) == 2
    meta = run_sweep(parse_sweep(raw), str(tmp_path / "s"), progress=False)
    assert meta["rollouts"] == 3 and meta["provenance"]["command"] == "sweep"
    assert len(meta["provenance"]["devices"]) == 2


# ---- fuzz: small sweep and tune configs ---------------------------------------------------------------

# Delays stay inside the default ring buffers, so every example of a vehicle shares one
# SimConfig (and so its compiled programs, through the run's compilation cache).
GRID_AXES = {"delay_scale": [0.5, 1.0, 2.0], "position_delay": [0.0, 0.007, 0.02],
             "mixer_delay": [0.0, 0.0015, 0.004], "motor_gain": [15.0, 40.0],
             "size_scale": [0.5, 0.8], "speed_scale": [0.7, 1.0]}
RANDOM_AXES = {"position_delay": {"low": 0.0, "high": 0.02},
               "mixer_delay": {"low": 0.0, "high": 0.004},
               "motor_gain": {"low": 15.0, "high": 60.0, "log": True},
               "size_scale": {"low": 0.4, "high": 0.9}}


@st.composite
def small_sweeps(draw):
    raw = {"vehicles": [draw(st.sampled_from(["crazyflie", "intel_aero"]))],
           "controllers": draw(st.lists(st.sampled_from(dcjax.CONTROLLER_NAMES), min_size=1,
                                        max_size=2, unique=True)),
           "trajectories": [draw(st.sampled_from(["circle", "figure8"]))],
           "duration": SHORT, "seed": draw(st.integers(0, 5)),
           "chunk_size": draw(st.sampled_from([2, 4])),   # few padded shapes: few compiles
           "compensators": draw(st.sampled_from(["known", "nominal"]))}
    grid_axes = draw(st.lists(st.sampled_from(sorted(GRID_AXES)), max_size=2, unique=True))
    raw["grid"] = {a: GRID_AXES[a][:draw(st.integers(1, 2))] for a in grid_axes}
    rand_axes = draw(st.lists(st.sampled_from(sorted(set(RANDOM_AXES) - set(grid_axes))),
                              max_size=2, unique=True))
    if rand_axes:
        raw["random"] = {"samples": draw(st.integers(1, 2)),
                         **{a: RANDOM_AXES[a] for a in rand_axes}}
    if draw(st.booleans()):                      # sometimes a malformed value somewhere
        key, value = draw(st.sampled_from([("duration", -1.0), ("chunk_size", 0),
                                           ("controllers", ["comb"]), ("seed", "x"),
                                           ("trajectories", [{"family": "circle", "r": 1}]),
                                           ("grid", {"motor_gain": [0.0]}),
                                           ("random", {"samples": 1, "mixer_delay": [0, 1]})]))
        raw[key] = value
    return raw, draw(st.sampled_from([1, 2]))


@settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                  HealthCheck.function_scoped_fixture])
@given(small_sweeps())
def test_fuzz_small_sweeps_raise_only_dcjax_errors_and_equal_single_rollouts(tmp_path, case):
    raw, n_devices = case
    try:
        spec = parse_sweep(raw)
    except DcjaxError:
        return
    if not 1 <= spec.n_rollouts <= 9:
        return
    out = tmp_path / f"s{abs(hash(json.dumps(raw, sort_keys=True)))}_{n_devices}"
    import dcjax.commands.sweep as sweep_mod

    devices = jax.local_devices()[:n_devices]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        chunks = sweep_mod.plan_chunks(spec, n_devices)
        for chunk in chunks:
            rows = np.arange(chunk.start, chunk.stop)
            args, _, _ = sweep_mod.build_batch(spec, chunk.vehicle, rows)
            got = runner.run_batch(*args, spec.config, devices=devices,
                                   pad_to=sweep_mod.chunk_rows(spec, n_devices))
            single = jax.jit(dcjax.rollout, static_argnames="config")
            for k in range(len(rows)):
                one = jax.tree.map(lambda x, k=k: x[k], args)
                np.testing.assert_allclose(got.rmse[k],
                                           float(single(*one, config=spec.config).rmse),
                                           rtol=BATCH_RTOL, atol=BATCH_ATOL)
    del out


@st.composite
def small_tunes(draw):
    raw = {"vehicle": draw(st.sampled_from(["crazyflie", "intel_aero"])),
           "controller": draw(st.sampled_from(["pos_dc", "mixer_dc", "comb_dc"])),
           "duration": SHORT, "seed": draw(st.integers(0, 3)),
           "train": {"trajectories": draw(st.lists(st.sampled_from(["circle", "figure8"]),
                                                   min_size=1, max_size=2, unique=True)),
                     "size_scale": [0.5, 0.8][:draw(st.integers(1, 2))]},
           "test": {"trajectories": ["circle"]},
           "optimizer": {"iterations": 1}}
    if draw(st.booleans()):
        raw["plant"] = {"random": {"samples": draw(st.integers(1, 2)),
                                   "mixer_delay": {"low": 0.0, "high": 0.004}}}
    if draw(st.booleans()):
        key, value = draw(st.sampled_from([("free", ["lead_xy"]), ("gradient", "backward"),
                                           ("plant", {"random": {"samples": 0}}),
                                           ("bounds", {"lead_eta": [0.1, 0.2]}),
                                           ("train", {"families": ["circle"]}),
                                           ("optimizer", {"iterations": -1})]))
        raw[key] = value
    return raw


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(small_tunes(), st.sampled_from([1, 2]))
def test_fuzz_small_tunes_raise_only_dcjax_errors(raw, n_devices):
    """Parsing and building the sharded, padded loss batch (1-4 rollouts on 1 or 2 devices)
    raise nothing but DcjaxError; a whole tune runs in test_tune_runs_on_an_odd_batch."""
    try:
        spec = parse_tune(raw)
    except DcjaxError:
        return
    ctrl = controller(spec.controller, spec.base)
    loss, (vehicles, trajs, weights) = make_loss(spec, ctrl, spec.train,
                                                 devices=jax.local_devices()[:n_devices])
    n = len(spec.plants) * len(spec.train)
    assert len(weights) % n_devices == 0 and len(weights) >= n
    assert float(np.sum(weights)) == pytest.approx(1.0) and np.count_nonzero(weights) == n


