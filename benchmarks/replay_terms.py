"""Which terms make the replay of real flights agree? (docs/replay.md, "The NanoBench flights")

    python benchmarks/replay_terms.py [--config configs/replay_nanobench.toml]
                                      [--out results/replay_terms.json]

Re-flies the config's flights (no what-if) four ways: the plant with and without its drag
(`drag_coeff`, identified from the accelerometer), each with the position loop flying on the
logged onboard estimate (`estimate = "logged"`) and on the simulated state (`"none"`); then the
config's own way with the plant's thrust ceiling (`thrust_to_weight`) 1 % lower and 1 % higher,
to show how close the fast flights fly to it. Prints,
per variant, how many re-flown flights meet each of replay's targets (ratio within 0.90–1.10,
predicted lag within 50 ms of the measured, replay error at most a quarter of the measured
RMSE) and each flight's numbers; writes them as JSON.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os

TARGETS = {"ratio": lambda r: 0.90 <= r["ratio"] <= 1.10,
           "lag": lambda r: abs(r["predicted_lag_s"] - r["measured_lag_s"]) <= 0.05 + 1e-9,
           "replay_error": lambda r: r["replay_error_m"] <= 0.25 * r["measured_rmse_m"]}


def summary(records: list[dict]) -> dict:
    flown = [r for r in records if r["excluded"] is None]
    fly = [r for r in flown if r["diverged_at_s"] is None]
    return {"flown": len(flown), "diverged": [r["log"] for r in flown if r not in fly],
            **{k: sum(bool(ok(r)) for r in fly) for k, ok in TARGETS.items()},
            "flights": {r["log"]: {k: r[k] for k in ("ratio", "measured_lag_s",
                                                      "predicted_lag_s", "replay_error_m",
                                                      "measured_rmse_m")}
                        for r in fly}}


def show(name: str, s: dict) -> None:
    print(f"{name:28s} of {s['flown']} re-flown: ratio {s['ratio']}, lag {s['lag']}, "
          f"replay error {s['replay_error']}; diverged {s['diverged'] or 'none'}")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default="configs/replay_nanobench.toml")
    parser.add_argument("--out", default="results/replay_terms.json")
    args = parser.parse_args(argv)

    import jax

    jax.config.update("jax_enable_x64", True)
    from dcjax.commands.replay import load_replay, replay

    spec = dataclasses.replace(load_replay(args.config), whatif={})
    out = {}
    for drag in (True, False):
        vehicle = (spec.vehicle if drag
                   else dataclasses.replace(spec.vehicle, drag_coeff=0.0))
        for estimate in ("logged", "none"):
            name = f"drag {'on' if drag else 'off'}, estimate {estimate}"
            records = replay(dataclasses.replace(spec, vehicle=vehicle, estimate=estimate), None,
                             progress=False)["flights"]
            out[name] = s = summary(records)
            show(name, s)
    for factor in (0.99, 1.01):
        name = f"thrust ceiling x{factor:g}"
        vehicle = dataclasses.replace(
            spec.vehicle, thrust_to_weight=factor * float(spec.vehicle.thrust_to_weight))
        records = replay(dataclasses.replace(spec, vehicle=vehicle), None,
                         progress=False)["flights"]
        out[name] = s = summary(records)
        show(name, s)
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(out, f, indent=2)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
