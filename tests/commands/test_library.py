"""The commands as Python functions: the config's vocabulary in, data out, nothing written until
`write`, and the files `write` makes are the command's."""

import json
import os
import pickle

import numpy as np
import pytest

import dcjax


def test_sweep_returns_its_rows_and_writes_only_when_asked(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    config = {"name": "tiny", "vehicles": ["crazyflie"], "controllers": ["comb_dc"],
              "trajectories": ["figure8"], "duration": 0.5,
              "grid": {"mixer_delay": [0.002, 0.006]}}
    result = dcjax.sweep(config)
    assert [r.plant_mixer_delay for r in result.rows] == pytest.approx([0.002, 0.006])
    assert all(isinstance(r.rmse_m, float) and r.diverged is False for r in result.rows)
    assert result.meta["rollouts"] == 2 and os.listdir(tmp_path) == []
    result.write("out")
    assert {"results.csv", "meta.json"} <= set(os.listdir(tmp_path / "out"))
    assert json.loads((tmp_path / "out" / "meta.json").read_text())["rollouts"] == 2
    # in a notebook: a one-line summary, the headline table, its fields listed, a DataFrame
    keys = len(result.meta)
    assert repr(result) == f"<dcjax sweep result: rows [2 records], meta {{{keys} keys}}>"
    table = result._repr_markdown_()
    assert " rmse_m " in table.splitlines()[2]           # the header row, after the summary
    assert table.count("\n|") == 4          # header, rule and two rows
    assert {"rows", "meta", "write", "to_pandas"} <= set(dir(result))
    frame = result.to_pandas()
    assert len(frame) == 2 and frame["rmse_m"].dtype == np.float32     # a float32 sweep
    assert frame["rmse_m"].tolist() == pytest.approx([r.rmse_m for r in result.rows], rel=1e-6)
    assert frame["diverged_at_s"].isna().all() and frame["diverged_at_s"].dtype.kind == "f"
    again = pickle.loads(pickle.dumps(result))
    assert again.rows == result.rows
    again.write("again")
    assert (tmp_path / "again" / "results.csv").read_bytes() == \
        (tmp_path / "out" / "results.csv").read_bytes()


def test_margin_returns_records_and_a_bad_config_is_one_error(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    result = dcjax.margin(vehicles=["crazyflie"], controllers=["comb_dc"],
                          trajectories=["figure8"], margins=["mixer_delay"], duration=1.0)
    (record,) = result.records
    assert record.margin == "mixer_delay" and record.value > record.nominal_value
    assert os.listdir(tmp_path) == []
    with pytest.raises(dcjax.DcjaxError, match="did you mean 'controllers'"):
        dcjax.margin(controlers=["comb_dc"])
    with pytest.raises(dcjax.DcjaxError, match="must be a TOML file's path or a dict"):
        dcjax.sweep(3)


def test_sweeps_of_nearby_lengths_share_one_program(tmp_path, monkeypatch):
    """2 and 5 grid values pad to the same bucket (8 rollouts per device): the second sweep
    compiles nothing, and its rows are its own."""
    monkeypatch.chdir(tmp_path)
    config = {"name": "bucket", "vehicles": ["crazyflie"], "controllers": ["comb_dc"],
              "trajectories": ["figure8"], "duration": 0.3,
              "grid": {"mixer_delay": [0.002, 0.006]}}
    first = dcjax.sweep(config)
    config["grid"] = {"mixer_delay": [0.0, 0.002, 0.004, 0.006, 0.008]}
    second = dcjax.sweep(config)
    assert second.meta["xla_compilations"] == 0 and len(second.rows) == 5
    by_delay = {r.plant_mixer_delay: r.rmse_m for r in second.rows}
    for r in first.rows:
        assert by_delay[r.plant_mixer_delay] == pytest.approx(r.rmse_m, rel=1e-6)
