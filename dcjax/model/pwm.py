"""Real vehicles' PWM → rotor-thrust maps and the firmware's 2nd-order low-pass (docs/model.md §8).

Shared by the identification (`dcjax.sysid.shooting`), which reads logged PWM through a map, and
the Crazyflie firmware controller (`dcjax.model.crazyflie_pid`), which commands PWM.
"""

from __future__ import annotations

import numpy as np

from dcjax.errors import DcjaxError

# Command → per-rotor thrust maps. coefficients (a2, a1, a0): f = a2 c² + a1 c + a0 in N, for
# the command c at the reference battery voltage; full_scale is the command at 100 % duty.
COMMAND_MAPS = {
    "forster2015": {
        "coefficients": (2.130295e-11, 1.032633e-6, 5.484560e-4),
        "full_scale": 65535.0,
        "source": ("J. Förster, 'System Identification of the Crazyflie 2.0 Nano Quadrocopter', "
                   "BSc thesis, ETH Zürich, 2015: per-rotor thrust (N) against the 16-bit PWM "
                   "command on a load cell"),
    },
}
# The Crazyflie firmware logs the PWM duty after its battery compensation (motors.c,
# motorsSetRatio), so the motor sees duty·vbat: the map reads the command at vbat_ref.
DEFAULT_VBAT_REF = 3.7     # V, a LiPo cell's nominal voltage


def rotor_thrust(command, vbat, coefficients, vbat_ref, scale):
    """Per-rotor thrust (N) of logged commands (..., 4) at battery voltage vbat (...,)."""
    a2, a1, a0 = coefficients
    c = command * (vbat / vbat_ref)[..., None] if vbat_ref else command
    return scale * ((a2 * c + a1) * c + a0) * (command > 0)


def command_for_thrust(thrust, vbat, coefficients, vbat_ref, scale):
    """The inverse of `rotor_thrust` (NumPy): the command that gives `thrust` (N)."""
    a2, a1, a0 = coefficients
    f = np.maximum(np.asarray(thrust) / scale, a0)
    c = (-a1 + np.sqrt(a1 * a1 + 4.0 * a2 * (f - a0))) / (2.0 * a2)
    return c / (np.asarray(vbat)[..., None] / vbat_ref) if vbat_ref else c


def butterworth2(cutoff_hz: float, dt: float):
    """(b, a) of a 2nd-order Butterworth low-pass at cutoff_hz sampled every dt: the bilinear
    transform with the cut-off pre-warped (K = tan(π fc dt)), as the Crazyflie firmware's lpf2p.
    y[n] = b0 x[n] + b1 x[n-1] + b2 x[n-2] − a1 y[n-1] − a2 y[n-2]."""
    if not 0.0 < cutoff_hz < 0.5 / dt:
        raise DcjaxError(f"a sensor low-pass at {cutoff_hz:g} Hz must lie in (0, {0.5 / dt:g}) "
                         f"Hz, below the Nyquist frequency of the grid at dt = {dt:g} s")
    return butterworth2_prewarped(np.tan(np.pi * cutoff_hz * dt))


def butterworth2_prewarped(k):
    """`butterworth2`'s (b, a) from the pre-warped cut-off K = tan(π fc dt): plain arithmetic, so
    K may be a NumPy or a JAX array (the firmware controller's traced cut-offs)."""
    root2 = 2.0 ** 0.5
    c = 1.0 + root2 * k + k * k
    b0 = k * k / c
    return (b0, 2.0 * b0, b0), (2.0 * (k * k - 1.0) / c, (1.0 - root2 * k + k * k) / c)
