"""The command layer: vehicle files, the shared config vocabulary, the batched runner, and a
fuzz test over small sweep and tune configs on 1 and 2 devices."""

import dataclasses
import json
import os
import subprocess
import sys
import tomllib
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import dcjax
from dcjax import DcjaxError, SimConfig
from dcjax.commands.config import parse_range, parse_trajectory_set
from dcjax.commands.outputs import provenance
from dcjax.commands.sweep import parse_sweep, run_sweep
from dcjax.commands.tune import compile_loss, make_loss, parse_tune
from dcjax.commands.vehicle_file import load_vehicle, vehicle_toml
from dcjax.model.controllers import controller, known_compensation
from dcjax.sim import runner

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# A batch padded for the devices runs the same float32 program per row as a single rollout,
# but XLA fuses a batched program differently: measured up to 1.7e-5 relative (0.2 s rollouts,
# 1 mm RMSE), as in test_sweep.SWEEP_RTOL.
BATCH_RTOL = 1e-4
# ... and an absolute floor for the tiniest errors: 1e-7 m, measured 2.7e-8 m at 0.2 mm RMSE.
BATCH_ATOL = 1e-7
SHORT = 0.2       # s: rollouts in the runner and fuzz tests (10 position ticks of the Aero)


def _leaves_equal(a, b):
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    return (jax.tree.structure(a) == jax.tree.structure(b)
            and all(np.asarray(x).dtype == np.asarray(y).dtype
                    and np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(la, lb)))


# ---- vehicle files ------------------------------------------------------------------------------

@pytest.mark.parametrize("make", [dcjax.crazyflie, dcjax.intel_aero])
@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_a_shown_vehicle_file_loads_back_to_exactly_the_same_vehicle(tmp_path, make, dtype):
    veh = make(dtype=dtype, mass=0.0371 if make is dcjax.crazyflie else 2.53, motor_gain=17.3)
    path = tmp_path / "v.toml"
    path.write_text(vehicle_toml(veh))
    back = load_vehicle(str(path), dtype=dtype)
    assert _leaves_equal(veh, back), (veh, back)
    text = path.read_text()
    for key in ("mass", "inertia", "motor_gain", "mixer_delay", "position_hz"):
        assert f"\n{key} = " in text
    assert "# kg:" in text and "# 1/s:" in text and "Table 5.1" in text


def test_a_base_file_holds_only_the_differences(tmp_path):
    (tmp_path / "heavy.toml").write_text('base = "crazyflie"\nmass = 0.040\n')
    (tmp_path / "slow.toml").write_text('base = "heavy.toml"\nmotor_gain = 12.0\nname = "slow"\n')
    slow = load_vehicle(str(tmp_path / "slow.toml"))
    expected = dcjax.crazyflie(mass=0.040, motor_gain=12.0, name="slow")
    assert _leaves_equal(slow, expected)
    heavy = load_vehicle(str(tmp_path / "heavy.toml"))
    assert heavy.name == "crazyflie" and float(heavy.mass) == pytest.approx(0.040)


BAD_FILES = [
    ("unknown key", 'base = "crazyflie"\nmas = 0.04\n', ["'mas'", "did you mean 'mass'"]),
    ("missing base", 'base = "nope.toml"\nmass = 0.04\n', ["'nope.toml'", "neither a preset"]),
    ("non-physical", 'base = "crazyflie"\nmass = -0.04\n', ["mass must be > 0", "-0.04"]),
    ("loop rates", 'base = "crazyflie"\nattitude_hz = 300.0\n',
     ["attitude period", "whole number"]),
    ("no base, incomplete", 'mass = 0.04\n', ["no base", "'arm'"]),
    ("wrong type", 'base = "crazyflie"\nmass = "heavy"\n', ["mass must be a number", "heavy"]),
]


@pytest.mark.parametrize("what,text,fragments", BAD_FILES, ids=[b[0] for b in BAD_FILES])
def test_a_bad_vehicle_file_names_the_file_the_key_and_the_value(tmp_path, what, text,
                                                                   fragments):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(DcjaxError) as info:
        load_vehicle(str(path))
    msg = str(info.value)
    assert "bad.toml" in msg
    for fragment in fragments:
        assert fragment in msg, msg


def test_vehicle_cli_shows_checks_and_refuses_with_one_error_line(tmp_path):
    cli = [sys.executable, "-m", "dcjax"]
    shown = subprocess.run(cli + ["vehicle", "show", "intel_aero"], capture_output=True,
                           text=True, cwd=REPO, timeout=120)
    assert shown.returncode == 0
    assert tomllib.loads(shown.stdout)["mass"] == pytest.approx(2.4)
    (tmp_path / "a.toml").write_text(shown.stdout)
    ok = subprocess.run(cli + ["vehicle", "check", str(tmp_path / "a.toml")], capture_output=True,
                        text=True, cwd=REPO, timeout=120)
    assert ok.returncode == 0 and "ok" in ok.stdout
    (tmp_path / "b.toml").write_text('base = "crazyflie"\nmotor_gian = 3.0\n')
    bad = subprocess.run(cli + ["vehicle", "check", str(tmp_path / "b.toml")],
                         capture_output=True, text=True, cwd=REPO, timeout=120)
    assert bad.returncode == 2
    lines = bad.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("dcjax: error:") and "motor_gain" in lines[0]


def test_an_edited_vehicle_file_flies_in_a_sweep_and_a_tune(tmp_path):
    """The chain: show a preset, edit mass, sweep it beside the preset, tune it."""
    text = vehicle_toml(dcjax.crazyflie()).replace("mass = 0.033 ", "mass = 0.045 ")
    (tmp_path / "my.toml").write_text(text)
    raw = {"vehicles": ["my.toml", "crazyflie"], "controllers": ["diff_flat"],
           "trajectories": ["figure8"], "duration": 1.0, "grid": {"position_delay": [0.01]}}
    spec = parse_sweep(raw, config_dir=str(tmp_path))
    run_sweep(spec, str(tmp_path / "out"), progress=False)
    import csv

    with open(tmp_path / "out" / "results.csv") as f:
        rows = {r["vehicle"]: r for r in csv.DictReader(f)}
    assert float(rows["my.toml"]["plant_mass"]) == pytest.approx(0.045)
    assert float(rows["crazyflie"]["plant_mass"]) == pytest.approx(0.033)
    heavy = dcjax.crazyflie(mass=0.045)
    m = dcjax.simulate(heavy, dcjax.diff_flat(heavy), dcjax.figure_eight(), SimConfig(duration=1.0))
    assert float(rows["my.toml"]["rmse_m"]) == pytest.approx(float(m.rmse), rel=1e-4)
    assert rows["my.toml"]["rmse_m"] != rows["crazyflie"]["rmse_m"]
    t = parse_tune({"vehicle": "my.toml", "controller": "mixer_dc", "duration": 0.5,
                    "train": {"trajectories": ["figure8"]}, "test": {"trajectories": ["circle"]},
                    "optimizer": {"iterations": 1}}, config_dir=str(tmp_path))
    assert float(t.base.mass) == pytest.approx(0.045) and t.vehicle == "my.toml"


# ---- the vocabulary -------------------------------------------------------------------------------

OLD_SPELLINGS = [
    ("a range as a list", lambda: parse_range("random.motor_gain", [12.0, 80.0]),
     "old spelling: write { low = 12.0, high = 80.0 }"),
    ("tune families", lambda: parse_trajectory_set("train", {"families": ["circle"]}),
     "write trajectories = ['circle']"),
    ("tune plant.random.seed", lambda: parse_tune({
        "plant": {"random": {"samples": 2, "seed": 1, "mixer_delay": {"low": 0, "high": 0.01}}},
        "train": {"trajectories": ["circle"]}, "test": {"trajectories": ["circle"]}}),
     "set the top-level seed"),
    ("tune [plant.random] list range", lambda: parse_tune({
        "plant": {"random": {"samples": 2, "mixer_delay": [0.0, 0.01]}},
        "train": {"trajectories": ["circle"]}, "test": {"trajectories": ["circle"]}}),
     "plant.random.mixer_delay must be a table"),
    ("tune [plant.random] malformed range", lambda: parse_tune({
        "plant": {"random": {"samples": 2, "mixer_delay": {"low": "a", "high": 0.01}}},
        "train": {"trajectories": ["circle"]}, "test": {"trajectories": ["circle"]}}),
     "plant.random.mixer_delay.low must be a number"),
    ("motor_gain range with low = 0 (sweep)", lambda: parse_sweep({
        "random": {"samples": 2, "motor_gain": {"low": 0.0, "high": 30.0}}}),
     "random.motor_gain: low must be > 0 1/s"),
    ("motor_gain range with low = 0 (tune)", lambda: parse_tune({
        "plant": {"random": {"samples": 2, "motor_gain": {"low": 0.0, "high": 30.0}}},
        "train": {"trajectories": ["circle"]}, "test": {"trajectories": ["circle"]}}),
     "plant.random.motor_gain: low must be > 0 1/s"),
    ("unknown vehicle", lambda: parse_sweep({"vehicles": ["crazyfly"]}),
     "did you mean 'crazyflie'"),
    ("missing vehicle file", lambda: parse_sweep({"vehicles": ["nope.toml"]}), "does not exist"),
]


@pytest.mark.parametrize("what,call,fragment", OLD_SPELLINGS, ids=[o[0] for o in OLD_SPELLINGS])
def test_old_spellings_and_bad_ranges_are_refused_with_the_new_spelling(what, call, fragment):
    with pytest.raises(DcjaxError) as info:
        call()
    assert fragment in str(info.value), str(info.value)


def test_tune_seed_is_read():
    raw = {"plant": {"random": {"samples": 3, "mixer_delay": {"low": 0.0, "high": 0.01}}},
           "train": {"trajectories": ["circle"]}, "test": {"trajectories": ["circle"]}}
    draws = [[float(p.mixer_delay) for p in parse_tune({**raw, "seed": s}).plants]
             for s in (0, 0, 1)]
    assert draws[0] == draws[1] and draws[0] != draws[2]


def test_trajectories_are_written_the_same_way_in_sweep_and_tune():
    entries = ["circle", {"family": "figure8", "width": 0.7, "period": 5.0}]
    sweep = parse_sweep({"trajectories": entries})
    tune_set = parse_trajectory_set("train", {"trajectories": entries})
    assert [p.family for p in sweep.trajectories] == ["circle", "figure8"]
    for path, leaves in zip(sweep.trajectories, tune_set):
        for k, v in path.leaves().items():
            np.testing.assert_array_equal(v, leaves[k])
    assert tune_set[1]["amplitude"][0] == pytest.approx(0.7)


def test_provenance_block_is_complete():
    p = provenance({"a": 1}, "test")
    for key in ("dcjax", "jax", "jaxlib", "devices", "platform", "config_sha256", "git_commit"):
        assert key in p
    assert p["config_sha256"] == provenance({"a": 1})["config_sha256"] != \
        provenance({"a": 2})["config_sha256"]
    assert len(p["devices"]) == len(jax.local_devices())


# ---- the runner -------------------------------------------------------------------------------------

def _random_batch(n, seed):
    rng = np.random.default_rng(seed)
    items = []
    for _ in range(n):
        veh = dcjax.intel_aero(position_delay=float(rng.uniform(0, 0.03)),
                               mixer_delay=float(rng.uniform(0, 0.005)),
                               motor_gain=float(rng.uniform(20, 60)))
        c = dcjax.CONTROLLER_NAMES[rng.integers(5)]
        path = dcjax.circle(radius=float(rng.uniform(0.3, 1.0)))
        items.append((veh, known_compensation(controller(c, veh), veh), path))
    return items


def test_any_batch_size_on_any_device_count_equals_single_rollouts():
    """Batches of 1-9 rollouts on 1 and 2 devices, whole or in chunks, padded by the runner to
    one shape per device count (so this compiles two batch programs)."""
    cfg = dcjax.sim.clock.capacities_for(dcjax.intel_aero(), SimConfig(duration=SHORT), 0.03, 0.005)
    items = _random_batch(9, seed=1)
    single = jax.jit(dcjax.rollout, static_argnames="config")
    expected = np.array([float(single(*it, config=cfg).rmse) for it in items])
    for n_devices, size in ((1, 3), (2, 4)):
        devices = jax.local_devices()[:n_devices]
        for n in range(1, 10):
            args = [dcjax.stack(list(col)) for col in zip(*items[:n])]
            got = runner.run_batch(*args, cfg, devices=devices, chunk_size=size, pad_to=size)
            np.testing.assert_allclose(got.rmse, expected[:n], rtol=BATCH_RTOL, atol=BATCH_ATOL)
    whole = runner.run_batch(*[dcjax.stack(list(col)) for col in zip(*items[:3])], cfg)
    np.testing.assert_allclose(whole.rmse, expected[:3], rtol=BATCH_RTOL, atol=BATCH_ATOL)   # padded 3 → 4


def test_the_small_sweep_that_crashed_runs_on_two_devices(tmp_path):
    """Issue 9's first sweep: 3 rollouts on 2 devices (IndivisibleError before the runner)."""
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
                                   pad_to=chunks[0].stop - chunks[0].start)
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


def test_tune_loss_on_an_odd_batch_over_two_devices_is_the_mean_of_the_real_rows():
    """3 training rollouts on 2 devices: the padded row has weight 0 and the loss is the mean
    over the 3 real rollouts (each measured with the same program, one-hot weights)."""
    spec = parse_tune({"vehicle": "crazyflie", "controller": "mixer_dc", "duration": 0.5,
                       "train": {"trajectories": ["circle", "figure8"], "size_scale": [0.5, 0.8]},
                       "test": {"trajectories": ["circle"]}, "optimizer": {"iterations": 1}})
    spec = dataclasses.replace(spec, train=spec.train[:3])
    ctrl = controller(spec.controller, spec.base)
    loss, (vehicles, trajs, weights) = make_loss(spec, ctrl, spec.train)
    assert len(weights) == 4 and weights[3] == 0
    program = compile_loss(loss, (vehicles, trajs, weights))
    theta = jnp.zeros(1, jnp.float32)
    per_row = [float(compile_loss(loss, (vehicles, trajs, np.eye(4, dtype=np.float32)[k]))(theta))
               for k in range(4)]
    assert float(program(theta)) == pytest.approx(np.mean(per_row[:3]), rel=1e-6)
    assert per_row[3] == per_row[2], "the padding repeats the last real row"


def test_one_summary_counts_diverged_and_keeps_them_out():
    m = dcjax.Metrics(rmse=np.array([0.01, 0.03, np.nan, 2.0]), max_err=np.zeros(4),
                      diverged=np.array([False, False, True, True]), diverged_at=np.zeros(4))
    s = dcjax.batch_summary(m)
    assert s["rollouts"] == 4 and s["diverged"] == 2
    assert s["mean_rmse_m"] == pytest.approx(0.02) and s["max_rmse_m"] == pytest.approx(0.03)
    assert "excluded_from_stats" not in s
    assert dataclasses.fields(dcjax.Metrics)[2].name == "diverged"
