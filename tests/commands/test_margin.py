"""`dcjax margin`: a reported margin is within budget and one step above it is not; the
delay-scale margin agrees with a sweep; bad input is refused."""

import json

import numpy as np
import pytest

import dcjax
from dcjax import DcjaxError
from dcjax.commands.margin import parse_margin, run_margin
from dcjax.sim.margin_search import Row, _flown, _within, vehicle_config
from dcjax.commands.sweep import parse_sweep, run_sweep
from dcjax.sim import runner

DURATION = 2.0     # s: long enough for the delays to matter, short enough for the suite
# A batched float32 program against a single rollout: XLA fuses them differently (~1e-5).
FLOAT32_RTOL = 1e-4


@pytest.fixture(scope="module")
def margins(tmp_path_factory):
    raw = {"vehicles": ["crazyflie"], "controllers": ["diff_flat", "comb_dc"],
           "trajectories": ["figure8"], "budget_cm": 5.0, "duration": DURATION,
           "coarse_points": 9,
           "ranges": {"position_delay": {"low": 0.0, "high": 0.15},
                      "mixer_delay": {"low": 0.0, "high": 0.05},
                      "delay_scale": {"low": 0.5, "high": 10.0}}}
    spec = parse_margin(raw)
    out = tmp_path_factory.mktemp("margin")
    # with the progress bar, as the CLI runs it (a bar of unknown total once broke the search)
    return spec, run_margin(spec, str(out), progress=True), out


def test_rollouts_at_a_margin_are_within_budget_and_one_step_above_are_not(margins):
    spec, result, _ = margins
    vehicle = spec.vehicle_of["crazyflie"]
    rows, values = [], []
    checked = 0
    for rec in result["records"]:
        if rec["censored"] is not None:
            continue
        row = Row(rec["controller"], [p.label for p in spec.paths].index(rec["trajectory"]),
                  rec["margin"])
        rows += [row, row]
        values += [rec["value"], rec["value"] + rec["resolution"]]
        assert rec["first_crossing"] == pytest.approx(rec["value"] + rec["resolution"])
        checked += 1
    assert checked >= 4, "most rows must find a crossing inside the searched ranges"
    m = runner.run_batch(*_flown(spec, vehicle, rows, values), vehicle_config(spec, vehicle))
    inside = _within(spec, m)
    np.testing.assert_array_equal(inside[0::2], True)
    np.testing.assert_array_equal(inside[1::2], False)


def test_outputs_and_nominal_rmse(margins):
    spec, result, out = margins
    saved = json.loads((out / "margin.json").read_text())
    assert saved["provenance"]["command"] == "margin"
    assert len(saved["records"]) == 2 * 3
    table = (out / "margin.md").read_text()
    assert "Comb. DC" in table and "Δ_η margin" in table
    assert (out / "margin.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    veh = dcjax.crazyflie()
    nominal = dcjax.simulate(veh, dcjax.comb_dc(veh), dcjax.figure_eight(),
                             dcjax.SimConfig(duration=DURATION))
    rec = next(r for r in result["records"] if r["controller"] == "comb_dc")
    assert rec["nominal_rmse_m"] == pytest.approx(float(nominal.rmse), rel=FLOAT32_RTOL)
    by = {(r["controller"], r["margin"]): r for r in result["records"]}
    # Compensation buys margin: Comb. DC tolerates a larger delay scale than Diff. Flat.
    assert by[("comb_dc", "delay_scale")]["value"] > by[("diff_flat", "delay_scale")]["value"]


def test_delay_scale_margin_agrees_with_a_sweep(tmp_path):
    """With a divergence budget (the 1 m bound), the margin lies between the last scale the
    sweep's 0.5 grid survived and the first it did not."""
    scales = np.arange(0.5, 6.01, 0.5)
    common = {"vehicles": ["intel_aero"], "controllers": ["diff_flat", "pos_dc"],
              "trajectories": ["circle"], "duration": 4.0}
    run_sweep(parse_sweep({**common, "grid": {"delay_scale": scales.tolist()}}),
              str(tmp_path / "sweep"), progress=False)
    import csv

    with open(tmp_path / "sweep" / "results.csv") as f:
        rows = list(csv.DictReader(f))
    spec = parse_margin({**common, "budget_cm": 100.0, "margins": ["delay_scale"],
                         "ranges": {"delay_scale": {"low": 0.5, "high": 6.0}}})
    result = run_margin(spec, str(tmp_path / "margin"), progress=False)
    for rec in result["records"]:
        ok = [float(r["delay_scale"]) for r in rows if r["controller"] == rec["controller"]
              and r["diverged"] == "false"]
        bad = [float(r["delay_scale"]) for r in rows if r["controller"] == rec["controller"]
               and r["diverged"] == "true"]
        first_bad = min(bad) if bad else np.inf
        survived = max([s for s in ok if s < first_bad], default=None)
        if rec["censored"] == "above_range":
            assert not bad
            continue
        assert survived is not None
        assert survived - 1e-9 <= rec["value"] < first_bad, (rec, survived, first_bad)


@pytest.mark.parametrize("raw,fragment", [
    ({"budget_cm": 0.0}, "budget_cm must be > 0"),
    ({"budget_cm": -1.0}, "budget_cm must be > 0"),
    ({"controllers": ["combdc"]}, "did you mean 'comb_dc'"),
    ({"trajectories": ["circel"]}, "did you mean 'circle'"),
    ({"margins": ["mixer"]}, "margins entry must be one of"),
    ({"ranges": {"position_delay": {"low": 0.0, "high": 0.5}}, "position_delay_capacity": 8},
     "raise position_delay_capacity to at least"),
    ({"ranges": {"mixer_delay": {"low": 0.0, "high": 0.0002}}}, "at least one step"),
    ({"ranges": {"delay_scale": [0.5, 6.0]}}, "old spelling"),
])
def test_bad_margin_input_is_refused(raw, fragment):
    with pytest.raises(DcjaxError) as info:
        parse_margin(raw)
    assert fragment in str(info.value), str(info.value)
