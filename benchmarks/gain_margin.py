"""How much margin does the shared gain set have? (docs/model.md §4: "state the margin you find".)

    python benchmarks/gain_margin.py [--out results/gain_margin.json]

Multiplies every feedback gain of each controller (K_p, K_v, K_I, K_q, K_ω, K_Iω, K_Dω) by one
factor and reports, per vehicle and controller, the range of factors for which both standard paths
(circle, figure-∞) fly 10 s without diverging at nominal delays.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    parser.add_argument("--out", default="results/gain_margin.json")
    args = parser.parse_args(argv)
    from dcjax.sim.runner import configure_jax

    configure_jax(None, cache=True)
    import numpy as np

    import dcjax
    from dcjax import SimConfig, rollout_batch, stack

    factors = np.round(np.arange(0.5, 2.01, 0.1), 2)
    gains = ("kp", "kv", "ki", "kq", "k_omega", "ki_omega", "kd_omega")
    report = {}
    for vname in ("intel_aero", "crazyflie"):
        veh = dcjax.model.vehicle.PRESETS[vname]()
        items = [(c, p, f) for c in dcjax.CONTROLLER_NAMES for p in ("circle", "figure8")
                 for f in factors]
        ctrls = []
        for c, _, f in items:
            base = dcjax.controller(c, veh)
            ctrls.append(dataclasses.replace(base, **{g: getattr(base, g) * f for g in gains}))
        trajs = [dcjax.circle() if p == "circle" else dcjax.figure_eight() for _, p, _ in items]
        m = rollout_batch(stack([veh] * len(items)), stack(ctrls), stack(trajs), SimConfig())
        ok = {}
        for k, (c, p, f) in enumerate(items):
            ok.setdefault(c, {}).setdefault(float(f), True)
            ok[c][float(f)] &= not bool(m.diverged[k])
        report[vname] = {}
        for c, by_f in ok.items():
            stable = [f for f, good in sorted(by_f.items()) if good]
            # the contiguous stable interval containing 1.0
            lo = hi = 1.0 if by_f.get(1.0) else None
            if lo is not None:
                while by_f.get(round(lo - 0.1, 2)):
                    lo = round(lo - 0.1, 2)
                while by_f.get(round(hi + 0.1, 2)):
                    hi = round(hi + 0.1, 2)
            report[vname][c] = {"stable_factor_range": [lo, hi], "stable_factors": stable}
            print(f"{vname:10s} {c:9s} stable for gain factors {lo} .. {hi} "
                  f"(tested {factors[0]}..{factors[-1]} in steps of 0.1)")
    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(report, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
