"""How much of an identified dead time is the IMU's low-pass filters? (docs/identify.md)

    python benchmarks/identify_filters.py [--out results/identify_filters.json]

Synthetic 100 Hz logs of the five plants of tests/test_identify.py (Δ_η 0-20 ms × 1/λ_η
20-80 ms, thrust scale 0.7, dcjax's own closed loop), their gyro and accelerometer low-passed as
the Crazyflie firmware does (2nd-order Butterworth at 80 and 30 Hz, run at 1 kHz) before the
noise and the 100 Hz sampling. Each log is fitted alone (`identify.identify_each`, as identify's
per-log estimates) twice: with the model's sensor filters off (model.gyro_lowpass_hz and
acc_lowpass_hz unset) and with them set to the firmware's values. Prints and writes the errors.
"""

from __future__ import annotations

import argparse
import json
import os

TRUTHS = [(0.0, 0.020), (0.0, 0.080), (0.020, 0.020), (0.020, 0.080), (0.010, 0.050)]
GYRO_HZ, ACC_HZ = 80.0, 30.0


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="results/identify_filters.json")
    args = parser.parse_args(argv)
    from dcjax.sim.runner import configure_jax

    configure_jax(1, cache=True)
    import jax
    import jax.numpy as jnp

    from dcjax.commands.identify import parse_identify
    from dcjax.model.vehicle import crazyflie
    from dcjax.sysid.fit import identify_each
    from dcjax.sysid.synthetic import synthetic_log

    jax.config.update("jax_enable_x64", True)
    logs = [synthetic_log(crazyflie(jnp.float64, mixer_delay=d, motor_gain=1.0 / tau),
                          thrust_scale=0.7, seed=i, duration=12.0, gyro_lowpass_hz=GYRO_HZ,
                          acc_lowpass_hz=ACC_HZ, path=f"synthetic_{i}")
            for i, (d, tau) in enumerate(TRUTHS)]
    grid = {"mixer_delay": {"start": 0.0, "stop": 0.03, "num": 7},
            "motor_time_constant": {"start": 0.015, "stop": 0.12, "num": 7, "log": True}}
    rows = []
    for label, filters in (("unmodelled", {}),
                           ("modelled", {"gyro_lowpass_hz": GYRO_HZ, "acc_lowpass_hz": ACC_HZ})):
        spec = parse_identify({"name": label, "logs": {"train": ["synthetic"]},
                               "model": {"window": 0.05, "stride": 0.05, **filters},
                               "fit": {"steps": 100, "learning_rate": 0.05, "grid": grid}})
        for (delay, tau), est in zip(TRUTHS, identify_each(spec, logs)):
            row = {"model": label, "true_mixer_delay": delay, "true_time_constant": tau,
                   "mixer_delay": est["mixer_delay"],
                   "time_constant": est["motor_time_constant"],
                   "thrust_scale": est["thrust_scale"],
                   "delay_error_ms": (est["mixer_delay"] - delay) * 1e3,
                   "time_constant_error": est["motor_time_constant"] / tau - 1.0,
                   "scale_error": est["thrust_scale"] / 0.7 - 1.0}
            rows.append(row)
            print(f"{label:>10}  true {delay * 1e3:4.1f} ms, {tau * 1e3:3.0f} ms:  Δ_η "
                  f"{row['delay_error_ms']:+.2f} ms, 1/λ_η {row['time_constant_error']:+.1%}, "
                  f"scale {row['scale_error']:+.2%}")
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump({"gyro_lowpass_hz": GYRO_HZ, "acc_lowpass_hz": ACC_HZ, "fits": rows}, f,
                  indent=2)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
