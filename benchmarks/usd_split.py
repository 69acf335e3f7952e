"""Why do the micro-SD logs split the actuation lag differently? (docs/identify.md, "At 1 kHz")

    python benchmarks/usd_split.py [--config configs/identify_crazyflie_usd.toml]
                                   [--out results/usd_split.json]

Fits the training logs of an identify config (by default the thrust log log10 and the roll /
pitch log log15) alone, as identify's per-log estimates, on subsets of their windows and with
the accelerometer's filter changed:

- all windows; the third whose collective command rises most over the window (against the
  50 ms before it), and the third whose command falls most: a motor that spins down slower than
  it spins up (a rising / falling asymmetry) fits a longer time constant on the falling third;
- all windows with the accelerometer's 30 Hz filter left out of the model: how much of the
  thrust log's dead time rests on that filter's 7.5 ms group delay.

Prints and writes Δ_η, 1/λ_η and their sum for each.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os

PER_WINDOW = ("start", "offset", "time", "omega0", "quat0", "vel_b0", "acc_xy0", "omega_hist",
              "gyro", "acc_z", "mask")


def subset(windows, keep):
    """The windows `keep` (indices) of a log's LogWindows."""
    return dataclasses.replace(windows, **{k: getattr(windows, k)[keep] for k in PER_WINDOW})


def command_change(windows, before_ticks: int):
    """Per window: its mean collective command minus the mean over `before_ticks` before it."""
    import numpy as np

    total = windows.command.sum(axis=1)
    steps = int(windows.offset.max())
    out = []
    for s in windows.start:
        now = total[s:s + steps].mean()
        then = total[max(s - before_ticks, 0):max(s, 1)].mean()
        out.append(now - then)
    return np.array(out)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default="configs/identify_crazyflie_usd.toml")
    parser.add_argument("--out", default="results/usd_split.json")
    args = parser.parse_args(argv)
    from dcjax.sim.runner import configure_jax

    configure_jax(2, cache=True)
    import jax
    import jax.numpy as jnp
    import numpy as np

    from dcjax.commands.identify import load_identify
    from dcjax.sysid import shooting
    from dcjax.sysid.fit import estimates, fit_each, grid_thetas, make_programs, read_logs

    jax.config.update("jax_enable_x64", True)
    spec = load_identify(args.config)
    rows = []

    def fit(label_sets, spec_used):
        """Each (label, windows) fitted alone in one batched call."""
        items = [w for _, w in label_sets]
        data = jax.tree.map(jnp.asarray, shooting.stack_windows(items))
        loss_fn, _, fit_fn, _ = make_programs(spec_used,
                                              max(shooting.window_steps(w) for w in items))
        thetas, _, scales = fit_each(data, grid_thetas(spec_used)[2], loss_fn, fit_fn, spec_used)
        for (label, w), th, sc in zip(label_sets, thetas, scales):
            est = estimates(spec_used, th, sc)
            row = {"case": label, "windows": int(w.start.shape[0]),
                   "mixer_delay_ms": est["mixer_delay"] * 1e3,
                   "time_constant_ms": est["motor_time_constant"] * 1e3,
                   "thrust_scale": est.get("thrust_scale")}
            row["total_ms"] = row["mixer_delay_ms"] + row["time_constant_ms"]
            rows.append(row)
            print(f"{label:<28} {row['windows']:4d} windows:  Δ_η {row['mixer_delay_ms']:5.2f} ms"
                  f"  1/λ_η {row['time_constant_ms']:5.1f} ms  sum {row['total_ms']:5.1f} ms")

    cases = []
    for entry, w in zip(spec.train, read_logs(spec, spec.train)):
        change = command_change(w, int(round(0.05 / spec.windows.dt)))
        low, high = np.quantile(change, [1 / 3, 2 / 3])
        cases += [(f"{entry.label} all", w),
                  (f"{entry.label} rising third", subset(w, np.nonzero(change >= high)[0])),
                  (f"{entry.label} falling third", subset(w, np.nonzero(change <= low)[0]))]
    fit(cases, spec)
    no_acc = dataclasses.replace(spec, windows=dataclasses.replace(spec.windows,
                                                                   acc_lowpass_hz=0.0))
    fit([(f"{e.label} all, no acc filter", w)
         for e, w in zip(spec.train, read_logs(no_acc, spec.train))], no_acc)
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump({"config": args.config, "rows": rows}, f, indent=2)


if __name__ == "__main__":
    main()
