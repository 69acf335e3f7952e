"""The compiled closed loop does not recompute more of what its fusions share (a count, not a
timing).

XLA's CPU backend computes a value that several fusions need once inside each fusion that
needs it; the operations inside the fusions of one position tick count that work,
deterministically for one jaxlib (any batch, any optimisation level). Measured with
`python benchmarks/fusion_counts.py` (Comb. DC): jaxlib 0.10.1 396 kernels and 12 252 fused ops
per position tick, jaxlib 0.12.1 368 kernels and 11 351. The bounds sit 5 % above: a change of
the model that adds a little work passes, one that makes the fusions recompute their shared
producers (the lane layout without fusion barriers: +70 % and more) fails.
"""

import jax
import pytest

from benchmarks.fusion_counts import closed_loop_hlo, per_position_tick

# fused ops per position tick, by jaxlib (major, minor): the count measured, +5 %
BOUND = {(0, 10): 12_870, (0, 12): 11_920}


def test_the_closed_loop_recomputes_no_more_than_it_did_per_position_tick():
    version = tuple(int(p) for p in jax.lib.__version__.split(".")[:2])
    if version not in BOUND:
        pytest.skip(f"no fused-op count measured on jaxlib {jax.lib.__version__}")
    with jax.enable_x64(False):        # as a float32 user runs it (the suite turns x64 on)
        kernels, ops = per_position_tick(closed_loop_hlo(batch=8, duration=0.1))
    assert kernels > 100        # the parse found the loop's kernels
    assert ops <= BOUND[version], (
        f"{ops} fused ops per position tick (bound {BOUND[version]}, {kernels} kernels): the "
        f"fusions recompute shared values")
