"""Test configuration: the only place (with the CLI) that changes global JAX config.

- x64 is enabled so the float64 checks (gradients against finite differences, the integrator
  against solve_ivp) can run; float32 paths build every array with an explicit dtype, and a
  test checks that a float32 rollout stays float32 with x64 on (no float64 creeping in).
- Two CPU devices, so sharded batches are tested as the CLI runs them on 2 cores.
- XLA's cheaper backend optimisation: the suite is mostly compilation (two thirds of its time
  at the default level), and -O0 without LLVM's expensive passes compiles a rollout in 2/3 of
  the time and runs it ~2.5x slower. Results differ from the default build by float32
  round-off only (1.6e-6 relative measured on a 4 s rollout), inside every named tolerance.
- XLA's older (non-"fusion emitter") CPU code generator for every program, also the ones
  tests jit themselves: dcjax's own programs ask for it (`runner.compiler_options`, faster
  to build and to run); it builds a rollout program in ~60 % of the time (2.8 s against
  4.6-5.0 s for a 2 s Crazyflie Comb. DC batch at -O0, paired, the same RMSE to 16 digits),
  and the suite ran in 199 s instead of 360 s with it; where the jaxlib has it.
- One persistent compilation cache for the whole run, shared with the CLI subprocesses that
  some tests start (through DCJAX_CACHE_DIR): a program compiled once — the same rollout for
  the same config and shapes, wherever it is built — is not compiled again within the run.
"""

import os
import subprocess
import sys
import tempfile

FLAGS = ("--xla_force_host_platform_device_count=2 --xla_backend_optimization_level=0 "
         "--xla_llvm_disable_expensive_passes=true")
# Known to some jaxlibs only (a newer one removed it, an older one lacks it): an XLA flag the
# jaxlib does not know aborts the process, so it is asked of a child process first.
OPTIONAL_FLAGS = ("--xla_cpu_use_fusion_emitters=false",)


def _known(flag: str) -> bool:
    probe = subprocess.run([sys.executable, "-c", "import jax; jax.devices()"],
                           env={**os.environ, "XLA_FLAGS": flag}, capture_output=True,
                           timeout=120)
    return probe.returncode == 0


if "XLA_FLAGS" not in os.environ:   # the pytest process; its workers inherit the result
    os.environ["XLA_FLAGS"] = " ".join([FLAGS, *(f for f in OPTIONAL_FLAGS if _known(f))])
# Made once by the pytest process, which removes it at the end; its xdist workers and their
# subprocesses inherit it.
_OWNS_CACHE = "DCJAX_CACHE_DIR" not in os.environ
if _OWNS_CACHE:
    os.environ["DCJAX_CACHE_DIR"] = tempfile.mkdtemp(prefix="dcjax-test-xla-")
CACHE_DIR = os.environ["DCJAX_CACHE_DIR"]

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_compilation_cache_dir", CACHE_DIR)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)


def pytest_sessionfinish(session, exitstatus):
    """The run's compilation cache goes with the run (workers finish before the controller)."""
    if _OWNS_CACHE and not hasattr(session.config, "workerinput"):
        import shutil

        shutil.rmtree(CACHE_DIR, ignore_errors=True)


# The heaviest test files, heaviest first (seconds on 2 cores, summed per file, measured
# 2026-12-21): xdist hands files to whichever worker is free in collection order, so starting
# with the longest lets the two workers finish together. Files not listed follow in their usual
# order.
HEAVIEST_FIRST = (
    "commands/test_tune_flights.py",   # 119 s
    "test_single_purpose_examples.py", # 85
    "commands/test_sweep.py",          # 84
    "sysid/test_fit.py",               # 77
    "sim/test_baselines.py",           # 76
    "commands/test_tune.py",           # 67
    "commands/test_identify.py",       # 66
    "sim/test_closed_loop.py",         # 65
    "commands/test_replay.py",         # 52
    "sim/test_delays.py",              # 38
    "test_examples.py",                # 38
    "commands/test_fuzz.py",           # 37
    "commands/test_margin.py",         # 31
    "commands/test_reproduce.py",      # 30
    "test_miscompile_guard.py",        # 28
    "model/test_crazyflie_pid.py",     # 26
    "sim/test_runner.py",              # 25
    "sim/test_validation.py",          # 19
    "model/test_dynamics.py",          # 15
    "sysid/test_logformats.py",        # 14
)


def pytest_collection_modifyitems(config, items):
    rank = {path: k for k, path in enumerate(HEAVIEST_FIRST)}
    tests = config.rootpath / "tests"

    def key(item):
        path = item.path.relative_to(tests).as_posix()
        return rank.get(path, len(rank))

    items.sort(key=key)          # stable: tests keep their order within a file
