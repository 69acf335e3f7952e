"""The one builder of compiled batch programs: jit, vmap, shard over the local devices, pad, chunk.

Every command (sweep, tune, reproduce, bench, margin, identify) runs its batches through here,
so any batch size works on any device count: a batch is padded (with copies of its last row)
to a multiple of the device count — and, when a caller asks, to a fixed size so that every
chunk reuses one executable — and the padding is cut off the results.
"""

from __future__ import annotations

import functools
import os
import warnings

import jax
import numpy as np

from dcjax.errors import DcjaxError
from dcjax.sim.clock import SimConfig, check_delays, check_precision
from dcjax.sim.closed_loop import rollout, rollout_positions, rollout_trace


def configure_jax(devices: int | None = None, cache: bool = True) -> None:
    """Set up JAX for this process before it is first used: `devices` CPU devices (default
    one per core, so that sharded batches use every core), multi-process initialisation when
    DCJAX_COORDINATOR is set, and the persistent compilation cache (`enable_compilation_cache`)
    when `cache`.

    From a notebook or script, call `dcjax.configure_jax()` once, right after the imports and
    before the first rollout; the CLI calls it itself. It changes process-wide JAX settings, so
    a library module never calls it.

    Args:
        devices: the number of CPU devices (default: `os.cpu_count()`).
        cache: also keep compiled programs on disk (`enable_compilation_cache`).

    Returns:
        None: it changes this process's JAX settings.

    Warns when JAX has already computed something in this process with another device
    count: its devices are fixed from then on (restart the kernel and call this first).
    """
    n = devices or os.cpu_count() or 1
    try:
        jax.config.update("jax_num_cpu_devices", n)
    except RuntimeError:              # the backend has started: its devices are fixed
        if len(jax.local_devices()) != n:
            warnings.warn(f"configure_jax came after JAX's first computation: this process "
                          f"keeps its {len(jax.local_devices())} device(s), not {n} (restart "
                          f"the kernel and call it right after the imports)", stacklevel=2)
    except AttributeError:            # an older JAX without the option: the XLA flag then
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "")
                                   + f" --xla_force_host_platform_device_count={n}")
    coordinator = os.environ.get("DCJAX_COORDINATOR")
    if coordinator:
        # Multi-process sweeps: must come before anything touches the XLA backend.
        jax.distributed.initialize(coordinator_address=coordinator,
                                   num_processes=int(os.environ["DCJAX_NUM_PROCESSES"]),
                                   process_id=int(os.environ["DCJAX_PROCESS_ID"]))
    if cache:
        enable_compilation_cache()


def enable_compilation_cache(cache_dir: str | None = None) -> str:
    """Keep JAX's compiled programs on disk, so that a new process (a notebook after a kernel
    restart, the next command) does not compile them again.

    Call `dcjax.enable_compilation_cache()` once, before the first rollout. It sets
    process-wide JAX configuration: call it from a notebook or script, never from a library
    module.

    Args:
        cache_dir: the folder (default `DCJAX_CACHE_DIR`, else ~/.cache/dcjax/xla, the
            commands' own).

    Returns:
        The folder.
    """
    cache_dir = cache_dir or os.environ.get(
        "DCJAX_CACHE_DIR", os.path.join(os.path.expanduser("~"), ".cache", "dcjax", "xla"))
    jax.config.update("jax_compilation_cache_dir", cache_dir)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    return cache_dir


def devices_of(devices=None) -> tuple:
    """The devices a batch is sharded over: the given ones, or every local device."""
    devices = tuple(devices) if devices is not None else tuple(jax.local_devices())
    if not devices:
        raise ValueError("no devices to run on")
    return devices


def batch_size(tree) -> int:
    """The leading (batch) axis length shared by every leaf of `tree`; a DcjaxError naming the
    leaf and the shapes for a leaf without one (an unstacked pytree) or with another length."""
    first = {}
    for path, leaf in jax.tree_util.tree_leaves_with_path(tree):
        name, shape = jax.tree_util.keystr(path), np.shape(leaf)
        if not shape:
            raise DcjaxError(f"batch leaf {name} has shape (): every leaf of a batch needs a "
                             f"leading batch axis (stack single pytrees with dcjax.stack)")
        first.setdefault(shape[0], (name, shape))
    if len(first) != 1:
        shown = "; ".join(f"{name} has shape {shape}" for name, shape in first.values())
        raise DcjaxError(f"batch leaves disagree on the batch size: {shown} (every leaf needs the "
                         f"same leading axis: dcjax.stack builds one)")
    return next(iter(first))


def padded_size(n: int, n_devices: int, at_least: int = 0) -> int:
    """The smallest multiple of n_devices that is >= max(n, at_least)."""
    size = max(n, at_least, 1)
    return -(-size // n_devices) * n_devices


SMALLEST_BUCKET = 8     # rollouts per device


def bucket_size(n: int, n_devices: int, cap: int) -> int:
    """Rollouts per compiled call for a batch of n: the first size of the ladder 8, 16, 32, ...
    rollouts per device at or above n, and never above `cap` (rounded up to the device count).

    Batches of different sizes within one rung share one program: a sweep of 2 grid values
    and one of 4 compile once between them. The padding flies at most twice the rows (a
    compile costs seconds; 1 000 padded 10 s rollouts cost about 1 s on 2 cores)."""
    top = padded_size(cap, n_devices)
    size = SMALLEST_BUCKET * n_devices
    while size < n and size < top:
        size *= 2
    return min(size, top)


def pad_rows(tree, size: int):
    """`tree` with its batch axis padded to `size` rows by repeating the last row (NumPy)."""
    def pad(x):
        x = np.asarray(x)
        extra = size - x.shape[0]
        return x if extra == 0 else np.concatenate([x, np.repeat(x[-1:], extra, axis=0)])

    return jax.tree.map(pad, tree)


def broadcast_rows(tree, n: int):
    """`tree` (one rollout's pytree) repeated as `n` rows along a new batch axis (NumPy views,
    no copies): the batch every command starts from before it sets its swept leaves."""
    return jax.tree.map(lambda x: np.broadcast_to(np.asarray(x), (n,) + np.shape(x)), tree)


def take_rows(tree, rows):
    return jax.tree.map(lambda x: np.asarray(x)[rows], tree)


def batch_sharding(devices):
    """Sharding of a batch axis over `devices` (a 1-D mesh), and the replicated sharding."""
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    mesh = Mesh(np.array(devices), ("batch",))
    return NamedSharding(mesh, PartitionSpec("batch")), NamedSharding(mesh, PartitionSpec())


def sharded_jit(fn, batched: tuple[bool, ...], devices=None, replicated_out: bool = True):
    """jit `fn` with the leading axis of each argument flagged in `batched` sharded over the
    devices and the other arguments replicated (e.g. the parameters of a gradient). The batched
    arguments' length must be a multiple of the device count (see `padded_size`)."""
    devices = devices_of(devices)
    shard, repl = batch_sharding(devices)
    return jax.jit(fn, in_shardings=tuple(shard if b else repl for b in batched),
                   out_shardings=repl if replicated_out else shard,
                   compiler_options=compiler_options(devices))


# XLA's CPU backend has two code generators for its fusions. The newer "fusion emitters" (this
# jaxlib's default) build the closed loop in ~1.5x the time and run it slower: paired on 2
# devices (docs/benchmarks.md), Comb. DC's forward program compiles in 3.6-4.2 s
# instead of 5.4-6.3 s and runs +4 % to +18 % faster at batch 256-16 384, the 4-parameter
# forward-mode gradient +52-58 %, the Monte-Carlo sweep +24 %, with the same RMSE (float32
# round-off). So every program here asks for the older one.
EMITTERS_OFF = {"xla_cpu_use_fusion_emitters": False}
# It also hands small batched dots and reductions to YNNPACK, one library call each. Since the
# delay lines are read by an elementwise select-and-sum (`dcjax.model.delay`), those calls only slow
# the closed loop down: with them on it ran x1.00 at batch 2, -31 % at 32 and -39 % at 256
# (Comb. DC, 2 devices), the forward-mode gradient -39 % at 256;
# reverse mode and the NanoBench identification within noise (docs/benchmarks.md).
# So every program turns them off.
YNN_OFF = {"xla_cpu_experimental_ynn_fusion_type": ""}


@functools.lru_cache(maxsize=None)
def _accepts(options: tuple) -> bool:
    """Whether this jaxlib's compiler knows these options (older ones do not: then none)."""
    try:
        jax.jit(lambda x: x + 1, compiler_options=dict(options)).lower(1.0).compile()
        return True
    except Exception:  # noqa: BLE001 - "No such compile option" on older jaxlibs
        return False


def compiler_options(devices) -> dict | None:
    """XLA options for a program on `devices`: `EMITTERS_OFF` and `YNN_OFF`, each only where
    the devices are CPUs and this jaxlib knows it."""
    if any(d.platform != "cpu" for d in devices):
        return None
    options = {k: v for k, v in {**EMITTERS_OFF, **YNN_OFF}.items() if _accepts(((k, v),))}
    return options or None


def missing_compiler_options(devices) -> list[str]:
    """The faster-code-generation options (`EMITTERS_OFF`, `YNN_OFF`) this jaxlib's CPU
    compiler does not know: programs then compile with XLA's defaults (a newer jaxlib removed
    the fusion-emitter switch), slower but the same rollouts."""
    if any(d.platform != "cpu" for d in devices):
        return []
    return [k for k, v in {**EMITTERS_OFF, **YNN_OFF}.items() if not _accepts(((k, v),))]


def jit(fn, **kwargs):
    """`jax.jit(fn, **kwargs)` with the `compiler_options` of the default device. It asks JAX
    for the devices, so call it once JAX is configured (never at import)."""
    return jax.jit(fn, compiler_options=compiler_options(jax.devices()[:1]), **kwargs)


@functools.lru_cache(maxsize=None)
def single_rollout_program(trace: bool):
    """jit(rollout) or jit(rollout_trace) for one rollout (config static) on the default device,
    built on first use (after JAX is configured) and shared by the API and the synthetic logs."""
    return jit(rollout_trace if trace else rollout, static_argnames=("config",))


@functools.lru_cache(maxsize=None)
def rollout_program(config: SimConfig, trace: bool, devices: tuple):
    """jit(vmap(rollout)) for `config`, inputs and outputs sharded over `devices` (cached, so a
    new batch of the same shape never compiles again)."""
    fn = functools.partial({True: rollout_trace, False: rollout,
                            "positions": rollout_positions}[trace], config=config)
    shard, _ = batch_sharding(devices)
    return jax.jit(jax.vmap(fn), in_shardings=shard, out_shardings=shard,
                   compiler_options=compiler_options(devices)), shard


def run_batch(vehicles, ctrls, trajs, config: SimConfig = SimConfig(), *, trace: bool = False,
              devices=None, chunk_size: int | None = None, pad_to: int = 0, on_done=None):
    """Fly a batch of rollouts (every leaf has a leading batch axis) and return NumPy results.

    Args:
        vehicles, ctrls, trajs: stacked pytrees of one batch size n (NumPy or JAX arrays).
        config: static settings; the plant delays must fit its ring buffers (checked).
        trace: also return the `Trace` of every rollout (memory grows with the horizon);
            "positions": only the position after every physics step, (n, steps, 3).
        devices: devices to shard over (default: every local device).
        chunk_size: rollouts per compiled call (default: the whole batch in one call).
        pad_to: pad every call to at least this many rollouts, so that batches of different
            sizes share one executable (e.g. the chunks of a sweep, the rounds of a bisection).
        on_done: called with the number of rollouts finished after each call.

    Returns:
        `Metrics` of NumPy arrays (n,), or (Metrics, Trace) with trace=True, or
        (Metrics, positions) with trace="positions".
    """
    check_precision(config.dtype)
    check_delays(vehicles, config)
    devices = devices_of(devices)
    n = batch_size({"vehicles": vehicles, "controllers": ctrls, "trajectories": trajs})
    chunk = n if chunk_size is None else max(1, int(chunk_size))
    size = padded_size(min(chunk, n), len(devices), pad_to)
    program, shard = rollout_program(config, trace, devices)
    parts = []
    for start in range(0, n, chunk):
        rows = np.arange(start, min(start + chunk, n))
        args = pad_rows(take_rows((vehicles, ctrls, trajs), rows), size)
        out = program(*jax.device_put(args, shard))
        parts.append(jax.tree.map(lambda x, m=len(rows): np.asarray(x)[:m], out))
        if on_done is not None:
            on_done(len(rows))
    return jax.tree.map(lambda *xs: np.concatenate(xs), *parts)
