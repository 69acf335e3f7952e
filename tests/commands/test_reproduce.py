"""`dcjax reproduce` end to end: files, schema, and claims computed from the numbers."""

import json

import pytest

from dcjax.commands.cli import main
from dcjax.commands.reproduce import evaluate_claims
from dcjax.model.controllers import CONTROLLER_NAMES


@pytest.fixture(scope="module")
def reproduced(tmp_path_factory):
    out = tmp_path_factory.mktemp("reproduce")
    assert main(["reproduce", "--out", str(out), "--delay-scales", "1,3,6"]) == 0
    return out


def test_reproduce_writes_every_output(reproduced):
    for name in ("results.json", "table.md", "fig_circle.png", "fig_figure8.png"):
        assert (reproduced / name).stat().st_size > 0, name
    with open(reproduced / "fig_circle.png", "rb") as f:
        assert f.read(8) == b"\x89PNG\r\n\x1a\n"


def test_the_python_function_returns_what_the_command_writes(reproduced, tmp_path,
                                                             monkeypatch):
    """`dcjax.reproduce`: the command's records, delay-scale study and table as data, and
    nothing written."""
    import dcjax

    monkeypatch.chdir(tmp_path)
    result = dcjax.reproduce(delay_scales=(1, 3, 6))
    assert list(tmp_path.iterdir()) == []
    for name, data in (("results.json", result.records), ("delay_scale.json",
                                                          result.delay_scale)):
        assert json.loads(json.dumps(data)) == \
            json.loads((reproduced / name).read_text())["records"], name
    assert result.table + "\n" == (reproduced / "table.md").read_text()


def test_results_schema_and_coverage(reproduced):
    records = json.loads((reproduced / "results.json").read_text())["records"]
    keys = {(r["vehicle"], r["trajectory"], r["controller"]) for r in records}
    assert len(records) == len(keys) == 20
    assert {k[0] for k in keys} == {"intel_aero", "crazyflie"}
    assert {k[1] for k in keys} == {"circle", "figure8"}
    assert {k[2] for k in keys} == set(CONTROLLER_NAMES)
    for r in records:
        assert 0 < r["rmse_m"] <= r["max_err_m"] < 1.0
        assert not r["diverged"]


def test_table_states_every_claim_and_matches_results(reproduced):
    table = (reproduced / "table.md").read_text()
    records = json.loads((reproduced / "results.json").read_text())["records"]
    for i in range(1, 6):
        assert f"**{i}." in table
    pid = next(r for r in records if (r["vehicle"], r["trajectory"], r["controller"])
               == ("intel_aero", "circle", "casc_pid"))
    assert f"{pid['rmse_m'] * 100:.2f}" in table


def test_claim_verdicts_follow_the_numbers():
    """Synthetic numbers where claims 1-4 clearly hold, then where claim 3 fails."""
    base = {"casc_pid": 0.10, "pos_dc": 0.020, "diff_flat": 0.030, "mixer_dc": 0.025,
            "comb_dc": 0.010}
    records = [{"vehicle": v, "trajectory": p, "controller": c,
                "rmse_m": r * (1.5 if v == "intel_aero" else 1.0)}
               for v in ("intel_aero", "crazyflie") for p in ("circle", "figure8")
               for c, r in base.items()]
    scaled = [{"vehicle": v, "trajectory": p, "controller": c, "delay_scale": s,
               "rmse_m": 0.01 * s if c == "comb_dc" else 0.5, "diverged": c != "comb_dc" and s > 1}
              for v in ("intel_aero", "crazyflie") for p in ("circle", "figure8")
              for c in base for s in (1.0, 4.0)]
    claims = evaluate_claims(records, scaled)
    assert [c["verdict"] for c in claims] == ["holds"] * 5
    for r in records:
        if (r["vehicle"], r["trajectory"], r["controller"]) == ("crazyflie", "figure8", "pos_dc"):
            r["rmse_m"] = 0.05
    assert evaluate_claims(records, scaled)[2]["verdict"] == "does not hold"


# The delay-scale study's ×1 rollouts are the nominal ones, flown by a second program (without
# the trace): XLA fuses the two differently, measured 1e-6 relative in float32.
SAME_ROLLOUT_RTOL = 1e-4


def test_claims_json_is_the_verdict_of_the_written_numbers(reproduced):
    """claims.json holds five verdicts, each recomputed here from results.json and
    delay_scale.json as written, with the run's provenance."""
    claims = json.loads((reproduced / "claims.json").read_text())
    records = json.loads((reproduced / "results.json").read_text())["records"]
    scaled = json.loads((reproduced / "delay_scale.json").read_text())["records"]
    assert claims["provenance"]["command"] == "reproduce"
    assert [c["claim"][:2] for c in claims["records"]] == ["1.", "2.", "3.", "4.", "5."]
    for c in claims["records"]:
        assert c["verdict"] in ("holds", "partly", "does not hold")
        assert c["holds"] == (c["verdict"] == "holds") and c["detail"]
    assert claims["records"] == evaluate_claims(records, scaled)


def test_delay_scale_json_covers_every_scale_and_starts_at_the_nominal_rollouts(reproduced):
    scaled = json.loads((reproduced / "delay_scale.json").read_text())
    assert scaled["provenance"]["command"] == "reproduce"
    recs = scaled["records"]
    keys = {(r["vehicle"], r["trajectory"], r["controller"], r["delay_scale"]) for r in recs}
    assert len(recs) == len(keys) == 2 * 2 * len(CONTROLLER_NAMES) * 3
    assert {k[3] for k in keys} == {1.0, 3.0, 6.0}
    nominal = {(r["vehicle"], r["trajectory"], r["controller"]): r["rmse_m"]
               for r in json.loads((reproduced / "results.json").read_text())["records"]}
    for r in recs:
        assert r["diverged"] in (True, False) and r["rmse_m"] > 0
        if r["delay_scale"] == 1.0:
            assert not r["diverged"]
            assert r["rmse_m"] == pytest.approx(
                nominal[(r["vehicle"], r["trajectory"], r["controller"])], rel=SAME_ROLLOUT_RTOL)
    # a scaled plant is harder: Casc. PID, which compensates nothing, is worse at ×3 than at ×1
    for v in ("intel_aero", "crazyflie"):
        for p in ("circle", "figure8"):
            at = {r["delay_scale"]: r for r in recs
                  if (r["vehicle"], r["trajectory"], r["controller"]) == (v, p, "casc_pid")}
            assert at[3.0]["diverged"] or at[3.0]["rmse_m"] > at[1.0]["rmse_m"], (v, p)
