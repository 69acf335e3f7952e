"""How large a request is, before anything is built: its rollouts and the memory they take.

Each command counts its rollouts from its config alone (no grid is built, nothing is flown)
and estimates their memory from the per-rollout costs below; past the limit it refuses with
one error that gives the count, the estimate and the flag that raises the limit. The costs
are measured (docs/errors.md, "Sizing"); the estimate is an upper-bound guide, not XLA's own
account.
"""

from __future__ import annotations

import dataclasses
import math

from dcjax.errors import DcjaxError

DEFAULT_MAX_MEMORY_GB = 8.0
LIMIT_FLAG = "--max-memory-gb"

# Host memory a command holds per rollout until its outputs are written: the sweep's points,
# metrics and result rows (results.csv is assembled from one record per rollout). Measured as
# the growth of peak RSS with the rollouts of `sweeps/monte_carlo.toml` (1 s flights): 2.6 kB
# per rollout from 2 000 to 20 000, 2.1 kB from 20 000 to 200 000; rounded up.
HOST_BYTES_PER_ROLLOUT = 3_000
# Device memory of one rollout inside a compiled forward program (carry, inputs, outputs):
# XLA's memory account is 4.9 MB at batch 4096 in float32 (docs/benchmarks.md); float64 doubles.
DEVICE_BYTES_PER_ROLLOUT = 1_200
# A trace (dcjax.sim.closed_loop.Trace) keeps 29 numbers per physics step.
TRACE_NUMBERS_PER_STEP = 29
# Reverse-mode gradients with checkpointing keep one carry per position tick: 353 MB for
# 1024 rollouts of 10 s (docs/benchmarks.md), i.e. about 35 kB per rollout and flown second.
REVERSE_BYTES_PER_ROLLOUT_SECOND = 35_000


@dataclasses.dataclass(frozen=True)
class Size:
    """A request's rollouts and its estimated peak memory (bytes)."""

    rollouts: int
    memory_bytes: float

    def __add__(self, other: Size) -> Size:
        """Both parts of one request (an upper bound: every part's memory counted)."""
        return Size(self.rollouts + other.rollouts, self.memory_bytes + other.memory_bytes)


def forward_size(rollouts: int, batch: int, dtype: str = "float32",
                 trace_steps: int = 0) -> Size:
    """Forward rollouts run `batch` at a time, each keeping its result row on the host and,
    with `trace_steps`, a trace of that many physics steps."""
    width = 8 if dtype == "float64" else 4
    per_device = DEVICE_BYTES_PER_ROLLOUT * width / 4
    trace = TRACE_NUMBERS_PER_STEP * width * trace_steps
    return Size(rollouts, rollouts * (HOST_BYTES_PER_ROLLOUT + trace)
                + min(rollouts, batch) * per_device)


def gradient_size(rollouts: int, duration_s: float, tangents: int, mode: str,
                  dtype: str = "float32") -> Size:
    """One gradient of a loss over `rollouts` rollouts of `duration_s`, forward mode carrying
    `tangents` tangents, or reverse mode with checkpointing."""
    width = 8 if dtype == "float64" else 4
    if mode == "reverse":
        per = REVERSE_BYTES_PER_ROLLOUT_SECOND * duration_s * width / 4
    else:
        per = DEVICE_BYTES_PER_ROLLOUT * (1 + tangents) * width / 4
    return Size(rollouts, rollouts * (per + HOST_BYTES_PER_ROLLOUT))


def grid_rollouts(axis_lengths, samples: int | None, groups: int) -> int:
    """Rollouts of a cartesian grid (its axes' lengths) × random samples × `groups`
    (vehicles × trajectories × controllers), counted without building the grid."""
    return math.prod(int(n) for n in axis_lengths) * (samples or 1) * groups


def _human(n_bytes: float) -> str:
    for unit, size in (("TB", 1e12), ("GB", 1e9), ("MB", 1e6)):
        if n_bytes >= size:
            return f"{n_bytes / size:.3g} {unit}"
    return f"{n_bytes / 1e3:.3g} kB"


def check_size(what: str, size: Size, max_memory_gb: float = DEFAULT_MAX_MEMORY_GB) -> Size:
    """Refuse (DcjaxError) a request whose estimated memory exceeds `max_memory_gb`."""
    if not (max_memory_gb > 0):
        raise DcjaxError(f"{LIMIT_FLAG} must be > 0, got {max_memory_gb!r}")
    if size.memory_bytes > max_memory_gb * 1e9:
        raise DcjaxError(
            f"{what} makes {size.rollouts:,} rollouts, an estimated {_human(size.memory_bytes)} "
            f"of memory, over the limit of {max_memory_gb:g} GB: make it smaller, or raise the "
            f"limit with {LIMIT_FLAG} (e.g. {LIMIT_FLAG} "
            f"{math.ceil(size.memory_bytes / 1e9 * 1.2)})")
    return size
