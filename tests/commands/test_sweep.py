"""The sweep engine: equals single rollouts, resumes after a kill, runs as two processes."""

import csv
import json
import os
import re
import signal
import socket
import subprocess
import sys
import time

import jax
import numpy as np
import pytest

import dcjax
from dcjax.commands.sweep import load_sweep, parse_sweep, run_sweep
from dcjax.sim.sweep_grid import plan_chunks
from dcjax.errors import DcjaxError
from dcjax.model.controllers import controller, known_compensation
from dcjax.sim.clock import SimConfig
from dcjax.sim.closed_loop import rollout

# The sweep builds its float32 inputs vectorised (e.g. Δ_f·scale in one array op), the single
# rollouts through the constructors: inputs differ by float32 round-off, which the closed loop
# amplifies to ~1e-5 relative in RMSE (measured 1.1e-5).
SWEEP_RTOL = 1e-4
REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

# The suite's XLA flags (tests/conftest.py: the cheaper backend optimisation) with one device, for
# the CLI subprocesses that must not see the suite's two.
ONE_DEVICE_XLA_FLAGS = re.sub(r"--xla_force_host_platform_device_count=\d+", "",
                              os.environ.get("XLA_FLAGS", "")) + \
    " --xla_force_host_platform_device_count=1"

SMALL = """
name = "small"
vehicles = ["crazyflie", "intel_aero"]
controllers = ["diff_flat", "comb_dc"]
trajectories = ["circle", "figure8"]
duration = 1.0
chunk_size = 6

[grid]
delay_scale = [0.5, 1.0, 2.0]

[random]
samples = 2
size_scale = { low = 0.6, high = 1.0 }
"""


def _write(tmp_path, text, name="small.toml"):
    path = tmp_path / name
    path.write_text(text)
    return str(path)


def _rows(out):
    with open(os.path.join(out, "results.csv")) as f:
        return list(csv.DictReader(f))


def test_sweep_equals_rollouts_run_one_by_one(tmp_path):
    spec = load_sweep(_write(tmp_path, SMALL))
    assert spec.n_rollouts == 2 * 2 * 2 * 3 * 2
    meta = run_sweep(spec, str(tmp_path / "out"), progress=False)
    rows = _rows(str(tmp_path / "out"))
    assert [int(r["index"]) for r in rows] == list(range(spec.n_rollouts))
    assert meta["xla_compilations"] <= meta["static_structures"] == 2
    single = jax.jit(rollout, static_argnames="config")
    cfg = SimConfig(duration=1.0)
    for r in rows[::5]:
        veh = dcjax.model.vehicle.PRESETS[r["vehicle"]]()
        s = float(r["delay_scale"])
        plant = dcjax.model.vehicle.scale_delays(veh, s)
        ctrl = known_compensation(controller(r["controller"], veh), plant)
        size = float(r["size_scale"])
        traj = (dcjax.circle(radius=size) if r["trajectory"] == "circle"
                else dcjax.figure_eight(width=size, height=0.35 * size))
        m = single(plant, ctrl, traj, config=cfg)
        np.testing.assert_allclose(float(r["rmse_m"]), float(m.rmse), rtol=SWEEP_RTOL)
        np.testing.assert_allclose(float(r["plant_position_delay"]),
                                   float(veh.position_delay) * s, rtol=1e-6)


def test_rerun_refuses_to_overwrite_and_is_bit_identical(tmp_path):
    spec = load_sweep(_write(tmp_path, SMALL))
    run_sweep(spec, str(tmp_path / "a"), progress=False)
    with pytest.raises(DcjaxError, match="--resume"):
        run_sweep(spec, str(tmp_path / "a"), progress=False)
    run_sweep(spec, str(tmp_path / "b"), progress=False)
    assert (tmp_path / "a" / "results.csv").read_bytes() == \
        (tmp_path / "b" / "results.csv").read_bytes()


def test_interrupted_sweep_resumes_without_loss_or_duplicates(tmp_path):
    spec = load_sweep(_write(tmp_path, SMALL))
    full = str(tmp_path / "full")
    run_sweep(spec, full, progress=False)
    part = str(tmp_path / "part")
    assert run_sweep(spec, part, progress=False, stop_after_chunks=2) == {"complete": False}
    assert not os.path.exists(os.path.join(part, "results.csv"))
    meta = run_sweep(spec, part, resume=True, progress=False)
    assert (tmp_path / "full" / "results.csv").read_text() == \
        (tmp_path / "part" / "results.csv").read_text()
    # The interrupted run died before recording its time; its rows are all in results.csv.
    assert meta["rollouts"] == spec.n_rollouts
    assert meta["rollouts_run"] == spec.n_rollouts - 2 * spec.chunk_size
    again = run_sweep(spec, part, resume=True, progress=False)   # nothing left: nothing lost
    assert again["rollouts_run"] == meta["rollouts_run"] and again["resumed_runs"] == 1
    assert again["wall_s"] >= meta["wall_s"] and again["compile_s"] == meta["compile_s"]


def test_kill_minus_9_mid_sweep_then_resume_equals_uninterrupted(tmp_path):
    cfg = _write(tmp_path, SMALL.replace("duration = 1.0", "duration = 2.0")
                 .replace("chunk_size = 6", "chunk_size = 2"))
    env = dict(os.environ, XLA_FLAGS=ONE_DEVICE_XLA_FLAGS)
    cmd = [sys.executable, "-m", "dcjax", "--devices", "1", "--no-cache", "sweep", cfg,
           "--no-progress"]
    out_killed = str(tmp_path / "killed")
    proc = subprocess.Popen(cmd + ["--out", out_killed], env=env, cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    chunks_dir = os.path.join(out_killed, "chunks")
    deadline = time.time() + 240
    while time.time() < deadline:
        done = [f for f in os.listdir(chunks_dir) if f.endswith(".csv")] if os.path.isdir(
            chunks_dir) else []
        if len(done) >= 3:
            break
        assert proc.poll() is None, proc.stderr.read().decode()
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    n_chunks = len(plan_chunks(load_sweep(cfg), 1))
    n_done = len([f for f in os.listdir(chunks_dir) if f.endswith(".csv")])
    assert 3 <= n_done < n_chunks, "the kill must land mid-sweep"
    assert not os.path.exists(os.path.join(out_killed, "results.csv"))
    cached = [c for c in cmd if c != "--no-cache"]   # the killed run was slow on purpose
    resumed = subprocess.run(cached + ["--out", out_killed, "--resume"], env=env, cwd=REPO,
                             capture_output=True, timeout=600)
    assert resumed.returncode == 0, resumed.stderr.decode()
    clean = subprocess.run(cached + ["--out", str(tmp_path / "clean")], env=env, cwd=REPO,
                           capture_output=True, timeout=600)
    assert clean.returncode == 0, clean.stderr.decode()
    assert (tmp_path / "killed" / "results.csv").read_text() == \
        (tmp_path / "clean" / "results.csv").read_text()


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_processes_with_jax_distributed_equal_one_process(tmp_path):
    cfg = _write(tmp_path, SMALL.replace('vehicles = ["crazyflie", "intel_aero"]',
                                         'vehicles = ["crazyflie"]'))
    base_env = dict(os.environ, XLA_FLAGS=ONE_DEVICE_XLA_FLAGS)
    cmd = [sys.executable, "-m", "dcjax", "--devices", "1", "sweep", cfg,
           "--no-progress"]
    single = subprocess.run(cmd + ["--out", str(tmp_path / "one")], env=base_env, cwd=REPO,
                            capture_output=True, timeout=600)
    assert single.returncode == 0, single.stderr.decode()
    port = _free_port()
    procs = []
    for pid in range(2):
        env = dict(base_env, DCJAX_COORDINATOR=f"127.0.0.1:{port}", DCJAX_NUM_PROCESSES="2",
                   DCJAX_PROCESS_ID=str(pid))
        procs.append(subprocess.Popen(cmd + ["--out", str(tmp_path / "two")], env=env, cwd=REPO,
                                      stdout=subprocess.PIPE, stderr=subprocess.PIPE))
    for p in procs:
        _, err = p.communicate(timeout=600)
        assert p.returncode == 0, err.decode()
    meta = json.loads((tmp_path / "two" / "meta.json").read_text())
    assert meta["processes"] == 2
    for pid in range(2):
        done = json.loads((tmp_path / "two" / f"done_{pid}.json").read_text())
        assert done["rollouts"] > 0, "both processes must do work"
    assert (tmp_path / "one" / "results.csv").read_text() == \
        (tmp_path / "two" / "results.csv").read_text()


def test_diverged_rollouts_are_flagged_and_kept_out_of_means(tmp_path):
    text = """
vehicles = ["crazyflie"]
controllers = ["casc_pid", "comb_dc"]
trajectories = ["circle"]
duration = 4.0
[grid]
delay_scale = [1.0, 5.0]
"""
    spec = parse_sweep(__import__("tomllib").loads(text))
    meta = run_sweep(spec, str(tmp_path / "d"), progress=False)
    rows = _rows(str(tmp_path / "d"))
    pid_big = next(r for r in rows if r["controller"] == "casc_pid" and r["delay_scale"] == "5.0")
    assert pid_big["diverged"] == "true" and float(pid_big["diverged_at_s"]) > 0
    summary = {s["controller"]: s for s in meta["summary"]}
    assert summary["casc_pid"]["diverged"] == 1 and summary["casc_pid"]["rollouts"] == 2
    ok = next(r for r in rows if r["controller"] == "casc_pid" and r["delay_scale"] == "1.0")
    assert summary["casc_pid"]["mean_rmse_m"] == pytest.approx(float(ok["rmse_m"]))
    assert np.isfinite(summary["casc_pid"]["mean_rmse_m"])


def test_ready_configs_parse_and_have_the_required_size():
    sweeps = os.path.join(REPO, "sweeps")
    ds = load_sweep(os.path.join(sweeps, "delay_scale.toml"))
    assert len(ds.points["delay_scale"]) >= 12 and ds.points["delay_scale"].max() >= 6
    assert ds.points["delay_scale"].min() <= 0.5 and ds.compensators == "known"
    assert load_sweep(os.path.join(sweeps, "delay_scale_mismatch.toml")).compensators == "nominal"
    grid = load_sweep(os.path.join(sweeps, "delay_grid.toml"))
    assert len(np.unique(grid.points["position_delay"])) >= 16
    assert len(np.unique(grid.points["mixer_delay"])) >= 16
    assert set(grid.controllers) == {"diff_flat", "comb_dc"}
    assert load_sweep(os.path.join(sweeps, "monte_carlo.toml")).n_rollouts >= 10_000
