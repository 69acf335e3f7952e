"""The one config vocabulary: old spellings refused with the new one, one trajectory syntax,
the seed, the provenance block."""

import os

import jax
import numpy as np
import pytest

from dcjax import DcjaxError
from dcjax.commands.config import parse_range, parse_trajectory_set
from dcjax.commands.outputs import provenance
from dcjax.commands.sweep import parse_sweep
from dcjax.commands.tune import parse_tune

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
# A batch padded for the devices runs the same float32 program per row as a single rollout,
# but XLA fuses a batched program differently: measured up to 1.7e-5 relative (0.2 s rollouts,
# 1 mm RMSE), as in test_sweep.SWEEP_RTOL.
BATCH_RTOL = 1e-4
# ... and an absolute floor for the tiniest errors: 1e-7 m, measured 2.7e-8 m at 0.2 mm RMSE.
BATCH_ATOL = 1e-7
SHORT = 0.2       # s: rollouts in the runner and fuzz tests (10 position ticks of the Aero)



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



def test_a_key_of_a_table_given_at_the_top_level_is_pointed_to_its_table():
    import dcjax

    with pytest.raises(dcjax.DcjaxError, match=r"'iterations' .*belongs in the \[optimizer\]"):
        dcjax.tune({"iterations": 5})
    with pytest.raises(dcjax.DcjaxError, match=r"'controlers'.*did you mean 'controller'\?"):
        dcjax.tune({"controlers": "comb_dc"})


def test_global_flags_come_before_or_after_the_command_and_paths_still_reads_with_a_warning(
        capsys):
    from dcjax.commands.cli import build_parser, main

    parser = build_parser()
    after = parser.parse_args(["sweep", "x.toml", "--no-cache", "--devices", "1"])
    before = parser.parse_args(["--no-cache", "--devices", "1", "sweep", "x.toml"])
    plain = parser.parse_args(["sweep", "x.toml"])
    assert (after.no_cache, after.devices) == (before.no_cache, before.devices) == (True, 1)
    assert (plain.no_cache, plain.devices, plain.max_memory_gb) == (False, None, 8.0)
    assert main(["margin", "--paths", "figure8", "--margins", "bogus"]) == 2
    err = capsys.readouterr().err
    assert "dcjax: warning: --paths is deprecated" in err and "use --trajectories" in err
