"""The plots of `dcjax identify`: the fit on a held-out log, the loss surface, per-log estimates."""

from __future__ import annotations

import numpy as np

from dcjax.commands.outputs import pyplot, save_figure
from dcjax.sysid.shooting import CHANNELS


def plot_fit(data, gyro, acc, label: str, set_name: str, out_file: str, dt: float,
             seconds: float = 4.0):
    """Measured against predicted body rates (with the log's profiled bias, as the loss scores
    them) and specific force over the first `seconds` of windows: each window is drawn from its
    (measured) start, so the jumps are re-initialisations. Padded windows are not drawn."""
    plt = pyplot()
    fig, axes = plt.subplots(4, 1, figsize=(10, 8), sharex=True)
    t_start = np.asarray(data.start) * dt
    real = np.asarray(data.mask).sum(axis=1) > 0
    t0 = t_start[real][0]
    shown = real & (t_start < t0 + seconds)
    measured = [data.gyro[..., 0], data.gyro[..., 1], data.gyro[..., 2], data.acc_z]
    predicted = [gyro[..., 0], gyro[..., 1], gyro[..., 2], acc]
    units = ["rad/s", "rad/s", "rad/s", "m/s²"]
    for ax, name, meas, pred, unit in zip(axes, CHANNELS, measured, predicted, units):
        first = np.nonzero(shown)[0][0]
        for w in np.nonzero(shown)[0]:
            n = int(np.asarray(data.mask[w]).sum()) + 1
            t = t_start[w] - t0 + np.asarray(data.time[w, :n])
            ax.plot(t, meas[w, :n], color="0.3", lw=1.0, label="measured" if w == first else None)
            ax.plot(t, pred[w, :n], color="C1", lw=1.2,
                    label="predicted (with the log's bias β·t)" if w == first else None)
        ax.set_ylabel(f"{name} ({unit})")
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right")
    axes[0].set_title(f"{label} ({set_name} log): model vs log, re-initialised every window")
    axes[-1].set_xlabel("time from the first window (s)")
    fig.tight_layout()
    save_figure(fig, out_file, dpi=120)
    plt.close(fig)


def plot_surface(spec, delays, taus, surface, joint: dict, out_file: str):
    """The training loss over (mixer_delay × motor time constant), the joint estimate marked."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7, 5))
    mesh = ax.pcolormesh(taus * 1e3, delays * 1e3, surface, shading="nearest", cmap="viridis")
    fig.colorbar(mesh, ax=ax, label="loss (mean NRMSE² over gyro x, y, z, acc z)")
    if "mixer_delay" in joint and "motor_time_constant" in joint:
        ax.plot(joint["motor_time_constant"] * 1e3, joint["mixer_delay"] * 1e3, "r*", ms=14,
                label="joint estimate")
        ax.legend()
    ax.set_xscale("log")
    ax.set_xlabel("motor time constant 1/λ_η (ms)")
    ax.set_ylabel("mixer delay Δ_η (ms)")
    ax.set_title(f"{spec.name}: loss on the training logs (thrust scale at hover)")
    fig.tight_layout()
    save_figure(fig, out_file, dpi=120)
    plt.close(fig)


def plot_per_log(result: dict, out_file: str):
    """Each log's estimates (fitted alone), train and test, against the joint estimate."""
    plt = pyplot()
    keys = [k for k in result["estimates"] if k not in ("motor_gain", "inertia")]
    fig, axes = plt.subplots(1, len(keys), figsize=(4 * len(keys), 0.35 * len(result["per_log"]) + 2),
                             sharey=True, squeeze=False)
    labels = [p["log"] for p in result["per_log"]]
    y = np.arange(len(labels))
    scale = {"mixer_delay": 1e3, "motor_time_constant": 1e3, "thrust_scale": 1.0,
             "flapping_moment": 1e4, "arm": 1e3, "kappa": 1e3, "drag_coeff": 1e3}
    unit = {"mixer_delay": "ms", "motor_time_constant": "ms", "thrust_scale": "",
            "flapping_moment": "1e-4 N m per m/s", "arm": "mm", "kappa": "mm",
            "drag_coeff": "1e-3 N s/m"}
    for ax, key in zip(axes[0], keys):
        vals = np.array([p["estimates"][key] for p in result["per_log"]]) * scale[key]
        colours = ["C0" if p["set"] == "train" else "C2" for p in result["per_log"]]
        ax.scatter(vals, y, c=colours)
        ax.axvline(result["estimates"][key] * scale[key], color="r", label="joint (train)")
        ax.set_xlabel(f"{key} ({unit[key]})" if unit[key] else key)
        ax.grid(alpha=0.3)
    axes[0][0].set_yticks(y, labels, fontsize=8)
    axes[0][0].legend(loc="best", fontsize=8)
    fig.suptitle("per-log estimates (blue: train, green: test; each log fitted alone)")
    fig.tight_layout()
    save_figure(fig, out_file, dpi=120)
    plt.close(fig)
