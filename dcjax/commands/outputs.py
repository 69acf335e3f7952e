"""What every command reads and writes, one way: config files, outputs, provenance, progress, plots.

- config files are read with clear errors (`read_toml`), outputs are written atomically
  (`atomic_write`, `write_json`), so a file is complete or absent;
- every JSON output carries one `provenance` block;
- `Progress` is the one progress reporter (lines and bars, off with `--no-progress`);
- `pyplot` is the one plotting setup (matplotlib on the file-only Agg backend).
"""

from __future__ import annotations

import contextlib
import glob
import hashlib
import json
import os
import platform
import shutil
import subprocess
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


def writable_folder(path: str, what: str = "output folder") -> str:
    """Prove an output folder writable before any work: create it (or find it), write and
    remove a file in it, and remove again the folders this check made (a run that is refused
    later leaves nothing behind). A DcjaxError names the path and why not: it is a file, it
    lies below a file, or it cannot be written."""
    full = os.path.abspath(path)
    if os.path.exists(full) and not os.path.isdir(full):
        raise DcjaxError(f"{what} {path!r} is a file, not a folder")
    above, made = full, []
    while not os.path.exists(above):
        made.append(above)
        above = os.path.dirname(above)
    if not os.path.isdir(above):
        raise DcjaxError(f"{what} {path!r} is below a file ({above!r})")
    probe = os.path.join(full, f".dcjax-write-test-{os.getpid()}")
    try:
        os.makedirs(full, exist_ok=True)
        with open(probe, "w") as f:
            f.write("")
        os.remove(probe)
    except OSError as exc:
        raise DcjaxError(f"{what} {path!r} cannot be written: {exc.strerror or exc}") from None
    finally:
        for folder in made:                  # deepest first
            with contextlib.suppress(OSError):
                os.rmdir(folder)
    return path


def writable_file(path: str, what: str = "output file") -> str:
    """An output file's path checked before any work: not a folder, its folder writable."""
    if os.path.isdir(path):
        raise DcjaxError(f"{what} {path!r} is a folder, not a file")
    writable_folder(os.path.dirname(path) or ".", f"the folder of {what} {path!r}")
    return path


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


@contextlib.contextmanager
def replaced_folder(out_dir: str):
    """Write a run's outputs into a fresh folder beside `out_dir` and swap it in when the run
    has written them all: an earlier run's folder is replaced whole, never mixed with this
    run's files, and a run killed before the swap leaves the earlier folder as it was. Folders
    that a killed earlier run left beside it are removed first."""
    out_dir = os.path.normpath(out_dir)
    for stale in glob.glob(f"{glob.escape(out_dir)}.tmp-*") + glob.glob(
            f"{glob.escape(out_dir)}.old-*"):
        suffix = stale.rsplit("-", 1)[-1]
        if not (suffix.isdigit() and _alive(int(suffix)) and int(suffix) != os.getpid()):
            shutil.rmtree(stale, ignore_errors=True)
    stage = f"{out_dir}.tmp-{os.getpid()}"
    os.makedirs(stage)
    try:
        yield stage
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        raise
    old = f"{out_dir}.old-{os.getpid()}"
    if os.path.exists(out_dir):
        os.rename(out_dir, old)
    os.rename(stage, out_dir)
    shutil.rmtree(old, ignore_errors=True)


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


def save_figure(fig, path: str, dpi: int = 110) -> None:
    """A matplotlib figure saved atomically (complete or absent), as `atomic_write`."""
    tmp = f"{path}.tmp.{os.getpid()}{os.path.splitext(path)[1]}"
    fig.savefig(tmp, dpi=dpi)
    os.replace(tmp, path)


def write_json(path: str, record: dict) -> None:
    """`record` as indented JSON, written atomically."""
    atomic_write(path, json.dumps(record, indent=1))


def config_hash(raw) -> str:
    """sha256 of a config, as canonical JSON (key order does not matter)."""
    text = json.dumps(raw, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()


def _git_commit() -> str | None:
    here = os.path.dirname(os.path.abspath(__file__))
    try:
        out = subprocess.run(["git", "-C", here, "rev-parse", "HEAD"], capture_output=True,
                             text=True, timeout=5)
    except (OSError, subprocess.SubprocessError):
        return None
    if out.returncode != 0:
        return None
    dirty = subprocess.run(["git", "-C", here, "status", "--porcelain", "--untracked-files=no"],
                           capture_output=True, text=True, timeout=5).stdout.strip()
    return out.stdout.strip() + ("-dirty" if dirty else "")


def provenance(raw_config=None, command: str | None = None) -> dict:
    """The block every JSON output carries: versions, devices, platform, config hash, commit."""
    import jax
    import jaxlib

    from dcjax import __version__

    return {"command": command, "dcjax": __version__, "jax": jax.__version__,
            "jaxlib": jaxlib.__version__, "python": platform.python_version(),
            "platform": platform.platform(), "processor": platform.processor(),
            "cpu_count": os.cpu_count(),
            "devices": [f"{d.platform}:{d.device_kind}" for d in jax.local_devices()],
            "process_count": jax.process_count(),
            "config_sha256": config_hash(raw_config) if raw_config is not None else None,
            "git_commit": _git_commit()}


class _NoBar:
    """A progress bar that shows nothing (progress off)."""

    def update(self, n=1):
        pass

    def set_postfix(self, **values):
        pass

    def close(self):
        pass


class Progress:
    """The progress reporter of every command: status lines and tqdm bars, or nothing at all.

    Args:
        enabled: report (the CLI's default; `--no-progress` turns it off).
    """

    def __init__(self, enabled: bool = True):
        self.enabled = bool(enabled)

    def say(self, text: str) -> None:
        """Print one status line (flushed, so it shows before a long compile)."""
        if self.enabled:
            print(text, flush=True)

    def bar(self, desc: str, total: int | None = None, initial: int = 0, unit: str = "rollout"):
        """A bar with `update(n)` and `close()`; `total=None` when the count is not known."""
        if not self.enabled:
            return _NoBar()
        from tqdm import tqdm

        return tqdm(total=total, initial=initial, desc=desc, unit=unit, smoothing=0.1)


def pyplot():
    """`matplotlib.pyplot` on the Agg backend: commands write PNG files and need no screen."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt
