"""Do whole-tick kinks in the delay bias or stall identification? (docs/identify.md)

    python benchmarks/identify_kinks.py [--out results/identify_kinks.json]

On a synthetic 100 Hz log of a known plant (Δ_η = 10 ms, 1/λ_η = 50 ms, thrust scale 0.7:
dcjax's own closed loop, as tests/test_identify.py makes them), it reports
- the identification loss and its gradient along Δ_η from 9 to 11 ms (the other parameters at
  the truth), and the one-sided derivatives at the whole ticks 9, 10 and 11 ms;
- the fit (Adam, the config's steps) from 16 starts, Δ_η 2-20 ms × 1/λ_η 30 or 80 ms: a kink
  that stalls the fit would leave the estimates at the whole tick nearest each start.
"""

from __future__ import annotations

import argparse
import json
import os


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="results/identify_kinks.json")
    args = parser.parse_args(argv)
    from dcjax.sim.runner import configure_jax

    configure_jax(1, cache=True)
    import jax
    import jax.numpy as jnp
    import numpy as np

    from dcjax.commands.identify import parse_identify
    from dcjax.model.vehicle import crazyflie
    from dcjax.sysid import shooting
    from dcjax.sysid.fit import (
        DELAY_UNIT,
        channel_variance,
        estimates,
        hover_scale,
        make_programs,
        theta_at,
    )
    from dcjax.sysid.synthetic import synthetic_log

    jax.config.update("jax_enable_x64", True)
    delay, tau, scale = 0.010, 0.050, 0.7
    log = synthetic_log(crazyflie(jnp.float64, mixer_delay=delay, motor_gain=1.0 / tau),
                        thrust_scale=scale, seed=4, duration=12.0)
    spec = parse_identify({"logs": {"train": ["synthetic"]},
                           "model": {"window": 0.05, "stride": 0.05},
                           "fit": {"steps": 150, "learning_rate": 0.05}})
    win = shooting.cut_windows(log, spec.windows, spec.motor_order)
    data = jax.tree.map(lambda x: jnp.asarray(x)[None], win)
    norm = channel_variance(jax.tree.map(np.asarray, data))
    # the scale coordinate is relative to scale0; 1.0 keeps θ's last entry = log(scale)
    scale0 = 1.0
    hover = hover_scale(spec, jax.tree.map(np.asarray, data))     # where each fit starts
    loss, _, fit, value_and_grad = make_programs(spec, shooting.window_steps(win))
    value_and_grad = jax.jit(value_and_grad)

    def theta(d, t=tau, s=scale):
        th = theta_at(spec, d, t)
        th[-1] = np.log(s / scale0)
        return jnp.asarray(th)

    per_second = 1.0 / DELAY_UNIT    # dL/dθ_delay → dL/dΔ_η
    profile = []
    for d in np.arange(0.009, 0.011 + 1e-9, 0.00025):
        value, grad = value_and_grad(theta(d), data, norm, scale0)
        profile.append({"mixer_delay_s": float(d), "loss": float(value),
                        "dloss_ddelay_per_s": float(grad[0]) * per_second})
    h = 1e-7                          # in θ: 1 ns of delay
    kinks = []
    for tick in (0.009, 0.010, 0.011):
        f0 = float(loss(theta(tick), data, norm, scale0))
        left = (f0 - float(loss(theta(tick) - jnp.eye(3)[0] * h, data, norm, scale0))) / h
        right = (float(loss(theta(tick) + jnp.eye(3)[0] * h, data, norm, scale0)) - f0) / h
        kinks.append({"tick_s": tick, "left_per_s": left * per_second,
                      "right_per_s": right * per_second,
                      "relative_jump": abs(right - left) / max(abs(left), abs(right))})
    fits = []
    for d0 in (0.002, 0.005, 0.008, 0.0095, 0.0105, 0.012, 0.015, 0.02):
        for t0 in (0.03, 0.08):
            th, history = fit(theta(d0, t0, hover), data, norm, scale0)
            est = estimates(spec, np.asarray(th), scale0)
            fits.append({"start_mixer_delay_s": d0, "start_time_constant_s": t0, **est,
                         "final_loss": float(np.asarray(history)[-1])})
    delays = np.array([f["mixer_delay"] for f in fits])
    taus = np.array([f["motor_time_constant"] for f in fits])
    result = {"truth": {"mixer_delay": delay, "motor_time_constant": tau, "thrust_scale": scale},
              "profile": profile, "one_sided_derivatives": kinks, "fits": fits,
              "fit_range": {"mixer_delay": [float(delays.min()), float(delays.max())],
                            "motor_time_constant": [float(taus.min()), float(taus.max())]}}
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(result, f, indent=2)
    for k in kinks:
        print(f"at {k['tick_s'] * 1e3:.0f} ms: dL/dΔ left {k['left_per_s']:+.4f}, right "
              f"{k['right_per_s']:+.4f} 1/s (relative jump {k['relative_jump']:.1e})")
    print(f"16 fits: mixer_delay {delays.min() * 1e3:.3f}-{delays.max() * 1e3:.3f} ms, time "
          f"constant {taus.min() * 1e3:.2f}-{taus.max() * 1e3:.2f} ms (truth 10 ms, 50 ms); "
          f"wrote {args.out}")


if __name__ == "__main__":
    main()
