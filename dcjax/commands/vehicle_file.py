"""Vehicle files: a user's airframe as TOML, accepted wherever a preset name is.

The keys are `make_vehicle`'s keyword names, in SI units. `base = "crazyflie"` (a preset, or
another vehicle file, relative to this one) supplies every key the file leaves out, so a file
holds only what differs. `vehicle_toml` writes a complete file (every key, its unit and where it
comes from) that `load_vehicle` reads back to exactly the same vehicle.

    base = "crazyflie"
    mass = 0.036            # kg: a heavier battery
    motor_gain = 15.0       # 1/s: identified from flight logs (dcjax identify)
"""

from __future__ import annotations

import os

import jax.numpy as jnp
import numpy as np

from dcjax.commands.outputs import read_toml
from dcjax.errors import DcjaxError, check_keys
from dcjax.model.vehicle import PRESET_PARAMS, Vehicle, make_vehicle
from dcjax.sim.clock import SimConfig, loop_structure

# key → (unit, where it comes from), in the order a shown file lists them.
FIELDS = {
    "name": ("", "label; a preset's name also picks its gain set (docs/model.md §4)"),
    "mass": ("kg", "m, O'Connell 2023, Table 5.1"),
    "inertia": ("kg m²", "diag(Jx, Jy, Jz) in the body frame, O'Connell 2023, Table 5.1"),
    "arm": ("m", "centre to rotor, X quad with rotors at ±45° (docs/model.md §1)"),
    "kappa": ("m", "rotor torque/thrust ratio κ of the allocation B (5.5)"),
    "thrust_to_weight": ("", "max total thrust / m|g|; rotor limit η_max = TW·m|g|/4 (§1)"),
    "motor_gain": ("1/s", "first-order motor gain λ_η of (5.6), O'Connell 2023, Table 5.1"),
    "mixer_delay": ("s", "transport delay Δ_η from mixer to motors (5.6), "
                    "O'Connell 2023, Table 5.1"),
    "position_delay": ("s", "transport delay Δ_f from position to attitude loop, "
                       "O'Connell 2023, Table 5.1"),
    "drag_coeff": ("N s/m", "linear drag f_A = -c·v of (5.3); 0 in the chapter"),
    "flapping_moment": ("N m per m/s", "moment c·(v_b × e_z) tilting away from the velocity "
                        "(docs/model.md §1); 0 in the chapter"),
    "position_hz": ("Hz", "position-loop rate, O'Connell 2023, Table 5.1 / Fig. 5.2"),
    "attitude_hz": ("Hz", "attitude-loop rate (computes ω_r)"),
    "mixer_hz": ("Hz", "rate loop + mixer rate (computes τ, u)"),
}
KEYS = set(FIELDS) | {"base"}


def preset_names() -> tuple[str, ...]:
    return tuple(PRESET_PARAMS)


def _file_params(path: str, seen: tuple = ()) -> dict:
    """make_vehicle keywords of a vehicle file, its base (recursively) filled in."""
    path = os.path.abspath(path)
    if path in seen:
        raise DcjaxError(f"vehicle file {path!r}: its base chain loops back to itself")
    raw = read_toml(path, "vehicle")
    check_keys(f"vehicle file {path!r}", raw, KEYS)
    base = raw.pop("base", None)
    if base is None:
        missing = sorted(set(FIELDS) - {"name", "drag_coeff", "flapping_moment"} - set(raw))
        if missing:
            raise DcjaxError(f"vehicle file {path!r} has no base, so it needs every key; missing "
                             f"{missing} (or add base = \"crazyflie\" / \"intel_aero\")")
        params = {}
    elif not isinstance(base, str):
        raise DcjaxError(f"vehicle file {path!r}: base must be a preset name {list(PRESET_PARAMS)} "
                         f"or a vehicle file path, got {base!r}")
    elif base in PRESET_PARAMS:
        params = dict(PRESET_PARAMS[base])
    else:
        base_path = base if os.path.isabs(base) else os.path.join(os.path.dirname(path), base)
        if not os.path.isfile(base_path):
            raise DcjaxError(f"vehicle file {path!r}: base {base!r} is neither a preset "
                             f"{list(PRESET_PARAMS)} nor an existing vehicle file")
        params = _file_params(base_path, seen + (path,))
    params.update(raw)
    params.setdefault("name", os.path.splitext(os.path.basename(path))[0])
    return params


def load_vehicle(path: str, dtype=jnp.float32) -> Vehicle:
    """Read a vehicle file (docs/vehicles.md).

    Args:
        path: the TOML file.
        dtype: the leaves' dtype.

    Returns:
        The `Vehicle`, named after the file unless it names itself.

    Raises:
        DcjaxError: naming the file, the key and the value: an unknown key (with the closest
            match), a missing base, a non-physical value, or loop rates that are not whole
            multiples of each other and of the default 1 ms physics step.
    """
    params = _file_params(path)
    try:
        if not isinstance(params.get("name"), str):
            raise DcjaxError(f"name must be a string, got {params.get('name')!r}")
        vehicle = make_vehicle(dtype=dtype, **params)
        loop_structure(vehicle, SimConfig(duration=1.0 / vehicle.position_hz))
    except DcjaxError as exc:
        raise DcjaxError(f"vehicle file {path!r}: {exc}") from None
    return vehicle


def _number(x, dtype) -> str:
    """The shortest decimal that reads back to exactly this value in the vehicle's dtype."""
    value = np.asarray(x, dtype).item() if dtype == np.float64 else np.float32(x)
    text = repr(float(value)) if dtype == np.float64 else str(value)
    return text if any(c in text for c in ".en") else text + ".0"


# What an identification's free parameter sets in a vehicle file (the thrust scale sets the
# thrust-to-weight ratio).
FITTED_KEYS = {"thrust_scale": "thrust_to_weight"}


def vehicle_toml(vehicle: Vehicle, fitted: tuple[str, ...] = ()) -> str:
    """Write a vehicle as a vehicle file.

    Args:
        vehicle: an unbatched `Vehicle`.
        fitted: the keys an identification fitted (its `free` names): their comment names the
            fit as their source instead of where the preset's value comes from.

    Returns:
        The TOML text: every key, with its unit and source as comments; `load_vehicle` reads
        it back to the same values.
    """
    dtype = np.dtype(np.asarray(vehicle.mass).dtype)
    lines = [f"# dcjax vehicle file: {vehicle.name} (SI units; keys are make_vehicle's keywords).",
             "# Add base = \"crazyflie\" and delete the keys you keep from the preset."]
    fitted_keys = {FITTED_KEYS.get(k, k) for k in fitted}
    for key, (unit, source) in FIELDS.items():
        if key in fitted_keys:
            source = source.split(",")[0].split(";")[0] + "; fitted by dcjax identify"
        value = getattr(vehicle, key)
        if key == "name":
            text = '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
        elif key == "inertia":
            text = "[" + ", ".join(_number(v, dtype) for v in np.asarray(value)) + "]"
        elif key.endswith("_hz"):
            text = repr(float(value))
        else:
            text = _number(value, dtype)
        comment = f"{unit}: {source}" if unit else source
        lines.append(f"{key} = {text}".ljust(42) + f"# {comment}")
    return "\n".join(lines) + "\n"
