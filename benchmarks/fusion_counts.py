"""Kernels and fused operations in the compiled closed loop, per position tick.

    python benchmarks/fusion_counts.py [--batch 4000]

XLA's CPU backend runs each fusion as one kernel over the batch; an operation that several
fusions need is computed again inside each of them. So the number of operations inside the
fusions of one position tick (the loop body, the attitude ticks it scans counted as often as they
run) measures that recomputation, and it is deterministic for one jaxlib: the test
`tests/sim/test_fusion_guard.py` holds it, with no timing.
"""

from __future__ import annotations

import argparse
import re

_HEADER = re.compile(r"^(ENTRY )?%?([\w.\-]+) .*\{$")
_CALLED = re.compile(r"(?:calls|body|to_apply|branch_computations)=\{?%?([\w.\-%, ]+)\}?")
_TRIPS = re.compile(r'known_trip_count":\{"n":"(\d+)"')


def computations(hlo_text: str) -> tuple[dict[str, list[str]], str]:
    """The compiled module's computations, name → instruction lines, and the entry's name."""
    comps, entry, current = {}, None, None
    for line in hlo_text.splitlines():
        header = _HEADER.match(line)
        if header:
            current = header.group(2)
            comps[current] = []
            entry = current if header.group(1) else entry
        elif current and line.startswith(" ") and line.strip():
            comps[current].append(line.strip())
    return comps, entry


def _called(line: str) -> list[str]:
    names = []
    for group in _CALLED.findall(line):
        names += [n.strip().lstrip("%") for n in group.split(",") if n.strip()]
    return names


def _fused_ops(comps, name) -> int:
    """Operations inside a fused computation (its parameters not counted), nested ones too."""
    ops = 0
    for line in comps[name]:
        if " parameter(" in line:
            continue
        ops += 1
        ops += sum(_fused_ops(comps, c) for c in _called(line) if c in comps)
    return ops


def cost(comps, name) -> tuple[int, int]:
    """(kernels, fused ops) that running computation `name` once executes: a fusion is one
    kernel; a while loop's body counts its known trip count times."""
    kernels = ops = 0
    for line in comps[name]:
        if " fusion(" in line:
            kernels += 1
            ops += sum(_fused_ops(comps, c) for c in _called(line) if c in comps)
            continue
        trips = _TRIPS.search(line)
        repeat = int(trips.group(1)) if (trips and " while(" in line) else 1
        for called in _called(line):
            if called in comps:
                k, o = cost(comps, called)
                kernels, ops = kernels + repeat * k, ops + repeat * o
    return kernels, ops


def _outer_loop_body(comps, name):
    """The body of the first while loop that running `name` reaches (through calls: a jaxlib
    may wrap a small loop in a call of its own), or None."""
    for line in comps[name]:
        if " while(" in line:
            return re.search(r"body=%?([\w.\-]+)", line).group(1)
        for called in _called(line):
            if called in comps and " fusion(" not in line:
                body = _outer_loop_body(comps, called)
                if body:
                    return body
    return None


def per_position_tick(hlo_text: str) -> tuple[int, int]:
    """(kernels, fused ops) of one position tick: the body of the outermost while loop (the
    scan over position ticks), inner loops counted as often as they run."""
    comps, entry = computations(hlo_text)
    body = _outer_loop_body(comps, entry)
    if body is None:
        raise ValueError("no while loop in the compiled program")
    return cost(comps, body)


def closed_loop_hlo(batch: int = 4000, controller: str = "comb_dc", duration: float = 1.0):
    """The compiled text of the forward program `dcjax bench` times, on the local devices."""
    import jax
    import numpy as np

    from dcjax.commands.bench import bench_inputs
    from dcjax.sim import runner
    from dcjax.sim.clock import SimConfig

    config = SimConfig(duration=duration)
    program, shard = runner.rollout_program(config, False, tuple(jax.local_devices()))
    args = jax.device_put(bench_inputs(batch, np.float32, controller), shard)
    return program.lower(*args).compile().as_text()


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=4000)
    args = parser.parse_args()
    from dcjax.sim.runner import configure_jax

    configure_jax(None, cache=False)
    import jax

    kernels, ops = per_position_tick(closed_loop_hlo(args.batch))
    print(f"jaxlib {jax.lib.__version__}: {kernels} kernels, {ops} fused ops per position tick "
          f"(Comb. DC, batch {args.batch})")
