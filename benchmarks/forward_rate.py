"""One forward program's rate, for paired comparisons of XLA options or settings.

    python benchmarks/forward_rate.py [--batch 4096] [--dt 0.001] [--controller comb_dc] [--numba]

Comb. DC by default, float32, 10 s rollouts of the Crazyflie's figure-∞, sharded over one CPU
device per core: the compile time, then the median of 3 timed calls after a warm-up (the calls
`dcjax bench` makes). XLA options go in XLA_FLAGS of the command, so that alternating two
commands compares them on the same machine minute by minute. Rates are per simulated second
too, so that a run at another physics step compares with one at 1 ms.
"""

from __future__ import annotations

import argparse
import statistics
import time

if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=4096)
    parser.add_argument("--dt", type=float, default=1e-3)
    parser.add_argument("--integrator", default="rk4")
    parser.add_argument("--controller", default="comb_dc")
    parser.add_argument("--numba", action="store_true", help="the numba baseline at 1 ms too")
    args = parser.parse_args()

    from dcjax.sim.runner import configure_jax

    configure_jax(None, cache=False)
    import jax
    import numpy as np

    from dcjax.commands import bench
    from dcjax.sim import runner
    from dcjax.sim.clock import SimConfig

    config = SimConfig(dt=args.dt, integrator=args.integrator)
    program, shard = runner.rollout_program(config, False, tuple(jax.local_devices()))
    inputs = jax.device_put(bench.bench_inputs(args.batch, np.float32, args.controller), shard)
    t0 = time.perf_counter()
    compiled = program.lower(*inputs).compile()
    compile_s = time.perf_counter() - t0
    wall = statistics.median(bench._time(compiled, inputs, 3))
    simulated = args.batch * config.duration / wall
    print(f"jax {jax.__version__}, dt {args.dt:g} s {args.integrator}, batch {args.batch}, "
          f"{args.controller}: compile {compile_s:.1f} s, {simulated:.4g} simulated s/s "
          f"= {simulated * 1000:.4g} rollout-steps/s at 1 ms")
    if args.numba:
        records, why = bench.bench_numba(SimConfig(), [args.controller], args.batch,
                                         ["float32"], 3, progress=False)
        if records:
            rate = records[0]["rollout_steps_per_s"]
            print(f"numba 1 ms: {rate:.4g} rollout-steps/s; dcjax / numba "
                  f"{simulated * 1000 / rate:.2f}")
        else:
            print(f"numba skipped: {why}")
