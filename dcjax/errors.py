"""The one exception type dcjax raises for bad input, and the checks that raise it.

Every boundary (constructors, config files, CLI flags) validates with these helpers so a
message always names the parameter, the value it got and what is allowed.
"""

from __future__ import annotations

import difflib
import math
from collections.abc import Iterable

import numpy as np


class DcjaxError(ValueError):
    """Bad input to dcjax: the message names the parameter, its value and what is allowed."""


def show(value) -> str:
    """A value as a person reads it: arrays as plain lists, not array(..., dtype=...)."""
    if hasattr(value, "tolist") and not isinstance(value, (str, bytes)):
        return repr(value.tolist())
    return repr(value)


def _as_float_array(name: str, value) -> np.ndarray:
    if isinstance(value, (str, bytes)) or (isinstance(value, (list, tuple)) and any(
            isinstance(v, (str, bytes, bool)) for v in value)):
        raise DcjaxError(f"{name} must be a number or array of numbers, got {show(value)} "
                         f"({type(value).__name__})")
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise DcjaxError(f"{name} must be a number or array of numbers, got {show(value)}") from exc
    return arr


def check_finite(name: str, value) -> np.ndarray:
    """Refuse NaN or inf anywhere in ``value``."""
    if isinstance(value, bool):
        raise DcjaxError(f"{name} must be a number, got the bool {value!r}")
    arr = _as_float_array(name, value)
    if arr.dtype == object:
        raise DcjaxError(f"{name} must be a number or array of numbers, got {show(value)}")
    if not np.all(np.isfinite(arr)):
        raise DcjaxError(f"{name} must be finite, got {show(value)}")
    return arr


def check_scalar(name: str, value) -> float:
    """A single finite number (refuses lists, arrays with a shape, strings, bools)."""
    arr = check_finite(name, value)
    if arr.ndim != 0:
        raise DcjaxError(f"{name} must be a single number, got {show(value)} (shape {arr.shape})")
    return float(arr)


def check_positive(name: str, value, unit: str = "") -> np.ndarray:
    """Finite and > 0 everywhere."""
    arr = check_finite(name, value)
    if not np.all(arr > 0):
        raise DcjaxError(f"{name} must be > 0{(' ' + unit) if unit else ''}, got {show(value)}")
    return arr


def check_nonnegative(name: str, value, unit: str = "") -> np.ndarray:
    """Finite and >= 0 everywhere."""
    arr = check_finite(name, value)
    if not np.all(arr >= 0):
        raise DcjaxError(f"{name} must be >= 0{(' ' + unit) if unit else ''}, got {show(value)}")
    return arr


def check_shape(name: str, value, shape: tuple[int, ...]) -> np.ndarray:
    arr = check_finite(name, value)
    if arr.shape != shape:
        raise DcjaxError(f"{name} must have shape {shape}, got shape {arr.shape}")
    return arr


def check_whole_multiple(name: str, period: float, step: float, step_name: str) -> int:
    """Return period/step when it is a whole number; otherwise refuse (never round silently)."""
    ratio = period / step
    n = int(round(ratio))
    if n < 1 or not math.isclose(ratio, n, rel_tol=1e-9, abs_tol=1e-9):
        raise DcjaxError(
            f"{name} = {period:g} s must be a whole number (>= 1) of {step_name} = {step:g} s; "
            f"it is {ratio:g} of them"
        )
    return n


def check_keys(where: str, given: Iterable[str], allowed: Iterable[str],
               sections: dict | None = None) -> None:
    """Refuse unknown keys: a key that belongs in one of `sections` ({table name: its keys})
    is pointed there, any other gets the closest allowed key."""
    allowed = sorted(allowed)
    for key in given:
        if key not in allowed:
            home = [name for name, keys in (sections or {}).items() if key in keys]
            close = difflib.get_close_matches(key, allowed, n=1)
            hint = (f"; it belongs in the [{home[0]}] table" if home
                    else f"; did you mean {close[0]!r}?" if close else "")
            raise DcjaxError(
                f"unknown key {key!r} in {where}{hint} Allowed keys: {', '.join(allowed)}"
            )


def check_choice(name: str, value, choices: Iterable[str]) -> str:
    choices = list(choices)
    if not isinstance(value, str) or value not in choices:
        close = difflib.get_close_matches(str(value), choices, n=1)
        hint = f"; did you mean {close[0]!r}?" if close else ""
        raise DcjaxError(f"{name} must be one of {choices}, got {show(value)}{hint}")
    return value


def check_number(name: str, value, positive: bool = False) -> float:
    """A finite Python number from a config (not a bool, not a string); > 0 when positive."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise DcjaxError(f"{name} must be a number, got {value!r} ({type(value).__name__})")
    if not math.isfinite(value):
        raise DcjaxError(f"{name} must be finite, got {value!r}")
    if positive and value <= 0:
        raise DcjaxError(f"{name} must be > 0, got {value!r}")
    return float(value)
