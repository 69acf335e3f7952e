"""The numba baseline of dcjax's closed loop alone (`dcjax.sim.baseline_numba`).

    python benchmarks/numba_baseline.py [--batch 4096] [--dtype float32] [--controller comb_dc]

An entry point, like the CLI, may set global JAX config (float64 when asked).
"""

import argparse
import time

import numpy as np


def main(argv=None):
    import jax

    from dcjax import SimConfig, controller, crazyflie, figure_eight
    from dcjax.sim.baseline_numba import pack, program, rate

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--batch", type=int, default=4096)
    ap.add_argument("--dtype", choices=("float32", "float64"), default="float32")
    ap.add_argument("--controller", default="comb_dc")
    ap.add_argument("--duration", type=float, default=10.0)
    args = ap.parse_args(argv)
    if args.dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    dt = np.dtype(args.dtype)
    veh = jax.tree.map(lambda x: x.astype(dt), crazyflie())
    one = (veh, controller(args.controller, veh, dtype=dt), figure_eight(dtype=dt))
    batch = jax.tree.map(lambda x: np.broadcast_to(x, (args.batch,) + x.shape), one)
    cfg = SimConfig(duration=args.duration, dtype=args.dtype)
    t0 = time.perf_counter()
    program(args.dtype)
    packed = pack(*batch, cfg)
    r = rate(packed, args.dtype)
    print(f"numba {args.controller} {args.dtype} batch {args.batch}: {r:.3g} rollout-steps/s "
          f"(setup + compile {time.perf_counter() - t0:.0f} s)")


if __name__ == "__main__":
    main()
