"""The `dcjax` command line: reproduce, sweep, tune, margin, identify, replay, log, vehicle, bench.

This module (with the test configuration) is the only place that changes global JAX config:
`dcjax.sim.runner.configure_jax` creates one CPU device per core (so sharded sweeps use every
core) and turns on JAX's persistent compilation cache, both before JAX is first used. The
commands are imported only when run, so `dcjax --help` answers at once.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import warnings

from dcjax import __version__  # the package is imported already: this module lives in it


def _vehicle_args(entries) -> dict:
    """--vehicle NAME|FILE (repeatable) → {label: Vehicle}, read like a config's vehicles."""
    from dcjax.commands.config import parse_vehicles

    return parse_vehicles("--vehicle", list(entries)) if entries else None


def _number_list(flag: str, text: str) -> tuple[float, ...]:
    from dcjax.errors import DcjaxError

    try:
        values = tuple(float(s) for s in text.split(","))
    except ValueError:
        raise DcjaxError(f"{flag} must be comma-separated numbers, got {text!r}") from None
    if not values or any(not (v > 0) or v == float("inf") for v in values):
        raise DcjaxError(f"{flag} values must be finite and > 0, got {text!r}")
    return values


def _cmd_reproduce(args) -> int:
    from dcjax.commands.reproduce import reproduce
    from dcjax.sim.clock import SimConfig

    scales = _number_list("--delay-scales", args.delay_scales)
    _, _, table = reproduce(args.out, SimConfig(duration=args.duration, delay_read=args.delay_read),
                            scales, vehicles=_vehicle_args(args.vehicle),
                            max_memory_gb=args.max_memory_gb)
    print()
    print(table)
    return 0


def _enable_x64_if_asked(dtype: str) -> None:
    import jax

    if dtype == "float64":
        jax.config.update("jax_enable_x64", True)


def _cmd_sweep(args) -> int:
    from dcjax.commands.sweep import load_sweep, run_sweep_file

    _enable_x64_if_asked(load_sweep(args.config, args.max_memory_gb).config.dtype)
    run_sweep_file(args.config, out_dir=args.out, resume=args.resume,
                   progress=not args.no_progress, chunk_size=args.chunk_size,
                   max_memory_gb=args.max_memory_gb)
    return 0


def _cmd_tune(args) -> int:
    from dcjax.commands.tune import run_tune_file, tune_dtype

    _enable_x64_if_asked(tune_dtype(args.config))
    run_tune_file(args.config, out_dir=args.out, progress=not args.no_progress,
                  resume=args.resume, max_memory_gb=args.max_memory_gb)
    return 0


def _cmd_bench(args) -> int:
    import jax

    from dcjax.commands.bench import run_bench

    jax.config.update("jax_enable_x64", True)   # float64 rows; float32 stays explicit
    jax.config.update("jax_enable_compilation_cache", False)   # compile times must be real

    vehicles = _vehicle_args([args.vehicle]) if args.vehicle else None
    label, vehicle = next(iter(vehicles.items())) if vehicles else ("crazyflie", None)
    run_bench(quick=args.quick, out_file=args.out, vehicle=vehicle, vehicle_label=label)
    return 0


def _cmd_margin(args) -> int:
    from dcjax.commands.margin import run_margin_file

    overrides = {}
    if args.vehicle:
        overrides["vehicles"] = list(args.vehicle)
    if args.controllers:
        overrides["controllers"] = args.controllers.split(",")
    if args.paths:
        warnings.warn("--paths is deprecated and goes in the next release: use --trajectories",
                      FutureWarning, stacklevel=2)
    if args.trajectories or args.paths:
        overrides["trajectories"] = (args.trajectories or args.paths).split(",")
    if args.margins:
        overrides["margins"] = args.margins.split(",")
    for key in ("budget_cm", "compensators", "duration", "delay_read"):
        if getattr(args, key) is not None:
            overrides[key] = getattr(args, key)
    run_margin_file(args.config, overrides, out_dir=args.out, progress=not args.no_progress,
                    max_memory_gb=args.max_memory_gb)
    return 0


def _cmd_identify(args) -> int:
    import jax

    from dcjax.commands.identify import run_identify_file

    jax.config.update("jax_enable_x64", True)   # identification runs in float64
    run_identify_file(args.config, out_dir=args.out, evaluate_plant=args.evaluate,
                      progress=not args.no_progress)
    return 0


def _cmd_replay(args) -> int:
    import jax

    from dcjax.commands.replay import run_replay_file

    jax.config.update("jax_enable_x64", True)   # replay runs in float64, as identify
    run_replay_file(args.config, out_dir=args.out, progress=not args.no_progress,
                    max_memory_gb=args.max_memory_gb)
    return 0


def _cmd_vehicle(args) -> int:
    from dcjax.commands.config import parse_vehicle
    from dcjax.commands.vehicle_file import vehicle_toml

    if args.action == "show":
        _, vehicle = parse_vehicle("vehicle", args.vehicle)
        sys.stdout.write(vehicle_toml(vehicle))
        return 0
    from dcjax.commands.vehicle_file import load_vehicle
    from dcjax.model.vehicle import atypical_values

    vehicle = load_vehicle(args.vehicle)
    for warning in atypical_values(vehicle):
        print(f"dcjax: warning: {args.vehicle}: {warning}", file=sys.stderr)
    print(f"{args.vehicle}: ok ({vehicle.name}: mass {float(vehicle.mass):g} kg, "
          f"λ_η {float(vehicle.motor_gain):g} 1/s, Δ_η {float(vehicle.mixer_delay) * 1e3:g} ms, "
          f"Δ_f {float(vehicle.position_delay) * 1e3:g} ms, loops {vehicle.position_hz:g}/"
          f"{vehicle.attitude_hz:g}/{vehicle.mixer_hz:g} Hz)")
    return 0


def _cmd_log(args) -> int:
    from dcjax.sysid.loginfo import format_info, log_info

    print(format_info(log_info(args.file, args.format)))
    return 0


class _Parser(argparse.ArgumentParser):
    """argparse with its errors in the commands' one-line form: `dcjax: error: ...`, exit 2."""

    def error(self, message):
        sys.stderr.write(f"dcjax: error: {self.prog}: {message} (see {self.prog} --help)\n")
        sys.exit(2)


class _CommandParser(_Parser):
    """A command's parser: it takes the global flags too (after the command's name), and so do
    its own sub-commands (`dcjax log info FILE --no-cache`)."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        _global_flags(self, defaults=False)


def _at_least_one(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 1, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def _positive(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {text!r}") from None
    if not value > 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text}")
    return value


def _global_flags(parser, defaults: bool) -> None:
    """The flags every command takes, before or after its name (`dcjax --no-cache sweep x.toml`
    and `dcjax sweep x.toml --no-cache` alike). A command's own copy has no defaults, so that
    it overrides the top-level value only when given."""
    keep = (lambda value: value) if defaults else (lambda value: argparse.SUPPRESS)
    parser.add_argument("--devices", type=_at_least_one, default=keep(None),
                        help="CPU devices to create (default: one per core)")
    parser.add_argument("--no-cache", action="store_true", default=keep(False),
                        help="disable JAX's persistent compilation cache")
    parser.add_argument("--max-memory-gb", type=_positive, default=keep(8.0), metavar="GB",
                        help="refuse a request whose estimated memory exceeds this "
                             "(default 8; docs/errors.md)")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="dcjax",
        description="JAX-vectorised multirotor simulator with actuation delays and first-order "
                    "delay compensation (O'Connell 2023, ch. 5).")
    _global_flags(parser, defaults=True)
    parser.add_argument("--version", action="version", version=f"dcjax {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_CommandParser)

    p = sub.add_parser("reproduce", help="run the chapter's experiment and check its claims")
    p.add_argument("--out", default="results/reproduce", help="output folder")
    p.add_argument("--duration", type=float, default=10.0, help="rollout length, s")
    p.add_argument("--delay-scales", default="1,2,3,4,5,6",
                   help="comma-separated delay scales for claim 5")
    p.add_argument("--vehicle", action="append", metavar="NAME|FILE",
                   help="fly this preset or vehicle file (repeatable; default: both presets, "
                        "whose comparison the chapter's claims need)")
    p.add_argument("--delay-read", default="exact", choices=("exact", "interpolate"),
                   help="fractional-delay semantics (docs/model.md §3)")
    p.set_defaults(func=_cmd_reproduce)

    p = sub.add_parser("sweep", help="run a parameter sweep from a TOML config")
    p.add_argument("config", help="sweep config (TOML); see docs/sweep.md")
    p.add_argument("--out", default=None, help="output folder (default: results/<config name>)")
    p.add_argument("--resume", action="store_true", help="finish an interrupted sweep")
    p.add_argument("--chunk-size", type=_at_least_one, default=None,
                   help="rollouts per compiled call (>= 1)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_sweep)

    p = sub.add_parser("tune", help="tune the delay compensation, or a vehicle's firmware gains "
                                    "through its replayed flights, by gradient descent")
    p.add_argument("config", help="tune config (TOML); see docs/tune.md")
    p.add_argument("--out", default=None, help="output folder (default: results/<config name>)")
    p.add_argument("--resume", action="store_true",
                   help="continue an interrupted tune (of the chapter's compensation)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_tune)

    p = sub.add_parser("margin", help="delay margins: how much latency each controller tolerates",
                       description="For each vehicle × controller × path: the largest Δ_f, the "
                                   "largest Δ_η and the largest delay scale that keep RMSE within "
                                   "the budget without divergence (0.5 ms / ×0.05 resolution).")
    p.add_argument("config", nargs="?", default=None,
                   help="optional margin config (TOML); the flags below override its keys")
    p.add_argument("--vehicle", action="append", metavar="NAME|FILE",
                   help="preset or vehicle file (repeatable; default: both presets)")
    p.add_argument("--controllers", default=None, help="comma-separated (default: all five)")
    p.add_argument("--trajectories", default=None,
                   help="comma-separated (default: circle,figure8)")
    p.add_argument("--paths", default=None, help=argparse.SUPPRESS)   # deprecated spelling
    p.add_argument("--margins", default=None,
                   help="comma-separated of position_delay,mixer_delay,delay_scale (default all)")
    p.add_argument("--budget-cm", type=float, default=None, help="RMSE budget, cm (default 5)")
    p.add_argument("--compensators", default=None, choices=("known", "nominal"),
                   help="known: estimates follow the plant (default); nominal: stay at Table 5.1")
    p.add_argument("--duration", type=float, default=None, help="rollout length, s (default 10)")
    p.add_argument("--delay-read", default=None, choices=("exact", "interpolate"),
                   help="fractional-delay semantics (default exact)")
    p.add_argument("--out", default=None, help="output folder (default: results/<name>)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_margin)

    p = sub.add_parser("bench", help="measure rollout throughput")
    p.add_argument("--quick", action="store_true",
                   help="a subset: every controller at batch 4096, warmed, and the baselines "
                        "(1-2 minutes)")
    p.add_argument("--out", default="results/bench.json", help="JSON output file")
    p.add_argument("--vehicle", default=None, metavar="NAME|FILE",
                   help="preset or vehicle file to fly (default: crazyflie)")
    p.set_defaults(func=_cmd_bench)

    p = sub.add_parser("identify", help="identify Δ_η, λ_η and the thrust scale from flight logs",
                       description="Fit the simulator's delay line, motor lag, X-quad allocation "
                                   "and rotational dynamics to logged motor commands, gyro and "
                                   "accelerometer (multiple shooting; docs/model.md §8). Writes "
                                   "identify.json, plant.toml and three plots.")
    p.add_argument("config", help="identify config (TOML); see docs/identify.md")
    p.add_argument("--out", default=None, help="output folder (default: results/<config name>)")
    p.add_argument("--evaluate", default=None, metavar="PLANT.toml",
                   help="score this vehicle file on the config's logs instead of fitting")
    p.add_argument("--no-progress", action="store_true", help="no progress lines")
    p.set_defaults(func=_cmd_identify)

    p = sub.add_parser("replay", help="re-fly logged flights with the firmware's controller",
                       description="Re-fly each logged flight's setpoint from its logged start "
                                   "state with the Crazyflie firmware's PID cascade on a plant "
                                   "(an identified plant.toml), all flights in one batch, and "
                                   "compare the prediction with what the vehicle did "
                                   "(docs/replay.md). Writes replay.json, replay.md and one "
                                   "plot per flight.")
    p.add_argument("config", help="replay config (TOML); see docs/replay.md")
    p.add_argument("--out", default=None, help="output folder (default: results/<config name>)")
    p.add_argument("--no-progress", action="store_true", help="no progress lines")
    p.set_defaults(func=_cmd_replay)

    p = sub.add_parser("log", help="describe a flight log",
                       description="What a flight log holds: its format, duration, each channel "
                                   "with its unit, rate and gaps, and what identify can fit "
                                   "from it.")
    lsub = p.add_subparsers(dest="action", required=True)
    q = lsub.add_parser("info", help="list a log's channels, units, rates and gaps")
    q.add_argument("file", help="a NanoBench CSV, a Crazyflie micro-SD log or a PX4 ULog")
    q.add_argument("--format", default=None,
                   choices=("nanobench", "crazyflie_usd", "px4_ulog"),
                   help="the log's format (default: from the file)")
    q.set_defaults(func=_cmd_log)

    p = sub.add_parser("vehicle", help="print or check a vehicle file",
                       description="Vehicle files are TOML with make_vehicle's keywords (SI), "
                                   "optionally base = \"crazyflie\" for the rest.")
    vsub = p.add_subparsers(dest="action", required=True)
    q = vsub.add_parser("show", help="print a complete vehicle file for a preset or file")
    q.add_argument("vehicle", metavar="NAME|FILE")
    q.set_defaults(func=_cmd_vehicle)
    q = vsub.add_parser("check", help="validate a vehicle file")
    q.add_argument("vehicle", metavar="FILE")
    q.set_defaults(func=_cmd_vehicle)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:           # --help, --version, or the one-line argument error
        return exc.code if isinstance(exc.code, int) else 2
    from dcjax.sim.runner import configure_jax

    with warnings.catch_warnings():     # called in-process again (tests): JAX has its devices
        warnings.simplefilter("ignore")
        configure_jax(args.devices, cache=not args.no_cache)
    from dcjax.errors import DcjaxError

    def _terminate(signum, _frame):
        raise KeyboardInterrupt(f"signal {signum}")

    # like Ctrl-C: finished chunks stay on disk; the caller's handler comes back afterwards
    previous = signal.signal(signal.SIGTERM, _terminate)
    shown = warnings.showwarning
    warnings.showwarning = _show_warning
    try:
        if getattr(args, "out", None) is not None:        # proved writable before any work
            from dcjax.commands.outputs import writable_file, writable_folder

            (writable_file if args.command == "bench" else writable_folder)(args.out)
        return args.func(args)
    except DcjaxError as exc:
        print(f"dcjax: error: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:             # `dcjax log info FILE | head -1`: end quietly
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 0
    except KeyboardInterrupt:
        print("dcjax: interrupted; finished chunks are saved (use --resume)", file=sys.stderr)
        return 130
    finally:
        signal.signal(signal.SIGTERM, previous)
        warnings.showwarning = shown


_SHOWN: set = set()


def _show_warning(message, category, filename, lineno, file=None, line=None):
    """A library warning on the command line: one `dcjax: warning:` line, each text once."""
    if str(message) not in _SHOWN:
        _SHOWN.add(str(message))
        print(f"dcjax: warning: {message}", file=sys.stderr)


if __name__ == "__main__":
    sys.exit(main())
