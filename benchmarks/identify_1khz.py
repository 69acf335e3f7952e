"""Does identify recover a known dead time and motor lag from 1 kHz logs? (docs/identify.md)

    python benchmarks/identify_1khz.py [--out results/identify_1khz.json]

Synthetic logs of six plants (Δ_η 0-20 ms × 1/λ_η 20-80 ms, and one near the micro-SD logs'
estimate: 3 ms, 75 ms), flown by dcjax's own closed loop with the mixer excitation of
`synthetic_log`, written as the Crazyflie micro-SD deck logs them (`synthetic.micro_sd_log`):
1 kHz, gyro and accelerometer through the firmware's 80 / 30 Hz low-pass filters, white noise of
the size measured on the shared logs, whole PWM counts, no pose, attitude or battery voltage.
Each log is fitted alone, with the filters modelled, as identify's per-log estimates. Prints and writes the errors; the target is Δ_η
within 0.3 ms and 1/λ_η within 5 %.
"""

from __future__ import annotations

import argparse
import json
import os

TRUTHS = [(0.0, 0.020), (0.0, 0.080), (0.020, 0.020), (0.020, 0.080), (0.010, 0.050),
          (0.003, 0.075)]


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="results/identify_1khz.json")
    args = parser.parse_args(argv)
    from dcjax.sim.runner import configure_jax

    configure_jax(2, cache=True)
    import jax
    import jax.numpy as jnp

    from dcjax.commands.identify import parse_identify
    from dcjax.model.vehicle import crazyflie
    from dcjax.sysid.fit import identify_each
    from dcjax.sysid.synthetic import micro_sd_log

    jax.config.update("jax_enable_x64", True)
    logs = [micro_sd_log(crazyflie(jnp.float64, mixer_delay=d, motor_gain=1.0 / tau),
                         thrust_scale=0.7, seed=i, path=f"synthetic_{i}")
            for i, (d, tau) in enumerate(TRUTHS)]
    grid = {"mixer_delay": {"start": 0.0, "stop": 0.03, "num": 7},
            "motor_time_constant": {"start": 0.015, "stop": 0.12, "num": 7, "log": True}}
    spec = parse_identify({"name": "1khz", "logs": {"train": ["synthetic"]},
                           "free": ["mixer_delay", "motor_gain", "thrust_scale"],
                           "model": {"window": 0.05, "stride": 0.05, "skip": 0.0,
                                     "gyro_lowpass_hz": 80.0, "acc_lowpass_hz": 30.0},
                           "fit": {"steps": 200, "learning_rate": 0.05, "grid": grid}})
    rows = []
    for (delay, tau), est in zip(TRUTHS, identify_each(spec, logs)):
        row = {"true_mixer_delay": delay, "true_time_constant": tau,
               "mixer_delay": est["mixer_delay"], "time_constant": est["motor_time_constant"],
               "thrust_scale": est["thrust_scale"],
               "delay_error_ms": (est["mixer_delay"] - delay) * 1e3,
               "time_constant_error": est["motor_time_constant"] / tau - 1.0,
               "scale_error": est["thrust_scale"] / 0.7 - 1.0}
        rows.append(row)
        print(f"true {delay * 1e3:4.1f} ms, {tau * 1e3:3.0f} ms:  Δ_η {row['delay_error_ms']:+6.3f} ms,"
              f"  1/λ_η {100 * row['time_constant_error']:+6.2f} %,"
              f"  scale {100 * row['scale_error']:+5.2f} %")
    worst = {"delay_error_ms": max(abs(r["delay_error_ms"]) for r in rows),
             "time_constant_error": max(abs(r["time_constant_error"]) for r in rows)}
    print(f"worst: Δ_η {worst['delay_error_ms']:.3f} ms, 1/λ_η {100 * worst['time_constant_error']:.2f} %")
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump({"rows": rows, "worst": worst}, f, indent=2)


if __name__ == "__main__":
    main()
