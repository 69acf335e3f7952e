"""Files at the boundary: config files read with clear errors, outputs written atomically."""

from __future__ import annotations

import os
import tomllib

from dcjax.errors import DcjaxError


def read_toml(path: str, kind: str) -> dict:
    """A TOML config as a dict; a missing or malformed file is a DcjaxError naming it."""
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except FileNotFoundError as exc:
        raise DcjaxError(f"{kind} config {path!r} does not exist") from exc
    except IsADirectoryError as exc:
        raise DcjaxError(f"{kind} config {path!r} is a folder, not a file") from exc
    except tomllib.TOMLDecodeError as exc:
        raise DcjaxError(f"{kind} config {path!r} is not valid TOML: {exc}") from exc


def config_name(path: str) -> str:
    """The default name of a config: its file name without the extension."""
    return os.path.splitext(os.path.basename(path))[0]


def atomic_write(path: str, text: str) -> None:
    """Write a file so that it is either complete or absent (rename is atomic on POSIX)."""
    tmp = f"{path}.tmp.{os.getpid()}"
    with open(tmp, "w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
