"""The compiled closed loop does not recompute what its fusions share (no timing: a count).

XLA's CPU backend computes a value that several fusions need once per fusion that needs it; the
operations inside the fusions of one position tick count that work, deterministically for one
jaxlib. Measured (`python benchmarks/fusion_counts.py`, Comb. DC, any batch, any optimisation
level): jaxlib 0.10.1 with multi-output fusion (`runner.FUSION_OPTIONS`) 442 kernels and
7 275 fused ops, without it 12 252 ops; jaxlib 0.12.1, which has no such option, 368 kernels
and 11 351 ops. The bounds sit 5 % above the counts with the options: a change of the model that
adds a little work passes, the recomputation coming back (+68 % on 0.10.1) fails.
"""

import jax

from benchmarks.fusion_counts import closed_loop_hlo, per_position_tick
from dcjax.sim.runner import known_fusion_options

# fused ops per position tick, by whether the jaxlib has multi-output fusion
BOUND = {True: 7_640, False: 11_920}


def test_the_closed_loop_computes_its_shared_values_once_per_position_tick():
    multi_output = "xla_cpu_use_multi_output_fusion" in known_fusion_options()
    with jax.enable_x64(False):        # as a float32 user runs it (the suite turns x64 on)
        kernels, ops = per_position_tick(closed_loop_hlo(batch=8, duration=0.1))
    assert kernels > 100        # the parse found the loop's kernels
    assert ops <= BOUND[multi_output], (
        f"{ops} fused ops per position tick (bound {BOUND[multi_output]}, {kernels} kernels): "
        f"fusions recompute shared values again")
