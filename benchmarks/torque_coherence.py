"""Where does a log's roll torque command explain its roll acceleration? (docs/identify.md:
why the identified model predicts roll and pitch worse than holding the rates.)

    python benchmarks/torque_coherence.py data/nanobench/B2_circle_*.csv

For each log: the roll torque the logged motor commands imply (Förster's map at the battery
voltage, then the simulator's own allocation (5.5) in dcjax's rotor order) and the roll angular acceleration
(the gyro's time derivative), over the airborne rows less 3 s after take-off and 1 s before the
end; their magnitude-squared coherence (Welch, 2.56 s Hann segments, half overlap) averaged per
frequency band, and the share of the command's power in each band. Aliasing of a 500 Hz
command into the 100 Hz log would show as command power at high frequency that the response
does not follow; an unmodelled slow torque as low coherence at low frequency.
"""

from __future__ import annotations

import argparse

import numpy as np

BANDS = ((0.3, 2.0), (2.0, 5.0), (5.0, 10.0), (10.0, 20.0), (20.0, 35.0), (35.0, 50.0))


def coherence(x, y, dt: float, n: int = 256):
    """(frequencies, |S_xy|²/(S_xx S_yy), S_xx) by Welch's method, Hann segments, 50 % overlap."""
    window = np.hanning(n)
    starts = range(0, len(x) - n, n // 2)
    fx = np.array([np.fft.rfft(window * (x[i:i + n] - x[i:i + n].mean())) for i in starts])
    fy = np.array([np.fft.rfft(window * (y[i:i + n] - y[i:i + n].mean())) for i in starts])
    sxx = np.mean(np.abs(fx) ** 2, axis=0)
    syy = np.mean(np.abs(fy) ** 2, axis=0)
    sxy = np.mean(np.conj(fx) * fy, axis=0)
    return np.fft.rfftfreq(n, dt), np.abs(sxy) ** 2 / (sxx * syy), sxx


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("logs", nargs="+", help="NanoBench CSV logs")
    parser.add_argument("--scale", type=float, default=0.727, help="command map scale")
    args = parser.parse_args(argv)
    from dcjax.errors import DcjaxError
    from dcjax.model.vehicle import allocation_matrix, crazyflie
    from dcjax.sysid.flightlog import load_log
    from dcjax.sysid.shooting import (
        COMMAND_MAPS,
        DEFAULT_VBAT_REF,
        NANOBENCH_MOTOR_ORDER,
        rotor_thrust,
    )

    roll_row = np.asarray(allocation_matrix(crazyflie()))[1]     # τx of the X-quad wrench (5.5)

    coh = {b: [] for b in BANDS}
    share = {b: [] for b in BANDS}
    for path in args.logs:
        try:
            log = load_log(path)
        except DcjaxError as err:          # e.g. a log whose streams run out of range
            print(f"skipped: {err}")
            continue
        first, stop = log.flight
        rows = slice(first + 300, stop - 100)
        commands = log.motors[:, [i - 1 for i in NANOBENCH_MOTOR_ORDER]]   # dcjax rotor order
        thrust = np.asarray(rotor_thrust(commands, log.vbat,
                                         COMMAND_MAPS["forster2015"]["coefficients"],
                                         DEFAULT_VBAT_REF, args.scale))
        roll_cmd = thrust @ roll_row
        roll_acc = np.gradient(log.gyro_b[:, 0], log.t)
        freq, c, sxx = coherence(roll_cmd[rows], roll_acc[rows], float(np.median(np.diff(log.t))))
        for lo, hi in BANDS:
            k = (freq >= lo) & (freq < hi)
            coh[(lo, hi)].append(float(c[k].mean()))
            share[(lo, hi)].append(float(sxx[k].sum() / sxx[1:].sum()))
    print(f"{len(coh[BANDS[0]])} logs: band (Hz), coherence mean (min-max), share of the "
          "command's power")
    for band in BANDS:
        print(f"  {band[0]:4.1f}-{band[1]:4.1f}  {np.mean(coh[band]):.2f} ({min(coh[band]):.2f}-"
              f"{max(coh[band]):.2f})  {np.mean(share[band]):.2f}")


if __name__ == "__main__":
    main()
