"""Plots for `dcjax sweep`, chosen by the axes a sweep has."""

from __future__ import annotations

import os

import numpy as np

from dcjax.commands.outputs import pyplot, save_figure
from dcjax.model.controllers import CONTROLLER_LABELS

COLORS = {"casc_pid": "tab:red", "pos_dc": "tab:orange", "diff_flat": "tab:blue",
          "mixer_dc": "tab:purple", "comb_dc": "tab:green"}


def _panels(spec):
    return [(v, t.label) for v in spec.vehicles for t in spec.trajectories]


def _panel_figure(plt, spec):
    """One panel per vehicle × trajectory, side by side: (figure, [(axes, vehicle, path)])."""
    panels = _panels(spec)
    fig, axes = plt.subplots(1, len(panels), figsize=(5 * len(panels), 4), squeeze=False)
    return fig, [(ax, v, t) for ax, (v, t) in zip(axes[0], panels)]


def _rows_of(rows, vehicle, trajectory, controller):
    return [r for r in rows
            if (r["vehicle"], r["trajectory"], r["controller"]) == (vehicle, trajectory, controller)]


def plot_against_axis(spec, rows, axis, out_file):
    """Median RMSE (over the other axes) against one axis, per controller; one panel per
    vehicle × trajectory; diverged rollouts are excluded and counted in the legend."""
    plt = pyplot()
    fig, panels = _panel_figure(plt, spec)
    for ax, v, t in panels:
        for c in spec.controllers:
            sel = _rows_of(rows, v, t, c)
            xs = sorted({float(r[axis]) for r in sel})
            med, n_div = [], 0
            for x in xs:
                vals = [float(r["rmse_m"]) for r in sel if float(r[axis]) == x
                        and r["diverged"] == "false"]
                n_div += sum(1 for r in sel if float(r[axis]) == x and r["diverged"] == "true")
                med.append(np.median(vals) * 100 if vals else np.nan)
            label = CONTROLLER_LABELS[c] + (f" ({n_div} diverged)" if n_div else "")
            ax.plot(xs, med, "o-", ms=3, color=COLORS[c], label=label)
        ax.set(title=f"{v} {t}", xlabel=axis, ylabel="RMSE [cm] (diverged omitted)",
               yscale="log")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    save_figure(fig, out_file, dpi=110)
    plt.close(fig)


def plot_heatmaps(spec, rows, x_axis, y_axis, out_file):
    """Mean RMSE over an x × y grid; diverged cells are shown grey."""
    plt = pyplot()
    panels = [(v, t, c) for v, t in _panels(spec) for c in spec.controllers]
    ncol = len(spec.controllers)
    nrow = len(panels) // ncol
    fig, axes = plt.subplots(nrow, ncol, figsize=(4.6 * ncol, 3.4 * nrow), squeeze=False,
                             constrained_layout=True)
    xs = np.unique(spec.points[x_axis])
    ys = np.unique(spec.points[y_axis])
    finite = [float(r["rmse_m"]) * 100 for r in rows if r["diverged"] == "false"]
    vmin, vmax = (min(finite), max(finite)) if finite else (1e-2, 1.0)
    from matplotlib.colors import LogNorm

    for ax, (v, t, c) in zip(axes.ravel(), panels):
        grid = np.full((len(ys), len(xs)), np.nan)
        for r in _rows_of(rows, v, t, c):
            if r["diverged"] == "false":
                i = np.searchsorted(ys, float(r[y_axis]))
                j = np.searchsorted(xs, float(r[x_axis]))
                grid[i, j] = float(r["rmse_m"]) * 100
        ax.set_facecolor("0.6")
        mesh = ax.pcolormesh(xs * 1e3, ys * 1e3, np.ma.masked_invalid(grid), shading="nearest",
                             norm=LogNorm(vmin=max(vmin, 1e-3), vmax=vmax), cmap="viridis")
        ax.set(title=f"{v} {t}: {CONTROLLER_LABELS[c]}", xlabel=f"plant {x_axis} [ms]",
               ylabel=f"plant {y_axis} [ms]")
    fig.colorbar(mesh, ax=axes, label="RMSE [cm] (grey: diverged)")
    save_figure(fig, out_file, dpi=110)
    plt.close(fig)


def plot_distribution(spec, rows, out_file):
    """Empirical CDF of RMSE per controller (Monte Carlo); diverged counted in the legend."""
    plt = pyplot()
    fig, panels = _panel_figure(plt, spec)
    for ax, v, t in panels:
        for c in spec.controllers:
            sel = _rows_of(rows, v, t, c)
            ok = np.sort([float(r["rmse_m"]) * 100 for r in sel if r["diverged"] == "false"])
            n_div = len(sel) - len(ok)
            if len(ok):
                ax.step(ok, np.arange(1, len(ok) + 1) / len(sel), where="post", color=COLORS[c],
                        label=f"{CONTROLLER_LABELS[c]} (median {np.median(ok):.2f} cm"
                              + (f", {n_div} diverged)" if n_div else ")"))
        ax.set(title=f"{v} {t}", xlabel="RMSE [cm]", ylabel="fraction of rollouts", xscale="log",
               ylim=(0, 1))
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    save_figure(fig, out_file, dpi=110)
    plt.close(fig)


def make_plots(spec, rows, out_dir):
    """Every plot that fits the sweep's axes; returns the files written."""
    written = []
    grid_axes = list(spec.raw.get("grid", {}))
    random_axes = [a for a in spec.raw.get("random", {}) if a != "samples"]
    if "delay_scale" in spec.axes:
        path = os.path.join(out_dir, "error_vs_delay_scale.png")
        plot_against_axis(spec, rows, "delay_scale", path)
        written.append(path)
    if {"position_delay", "mixer_delay"} <= set(grid_axes):
        path = os.path.join(out_dir, "heatmap_delays.png")
        plot_heatmaps(spec, rows, "position_delay", "mixer_delay", path)
        written.append(path)
    if random_axes:
        path = os.path.join(out_dir, "distribution.png")
        plot_distribution(spec, rows, path)
        written.append(path)
    for axis in grid_axes:
        if axis != "delay_scale" and len(grid_axes) == 1:
            path = os.path.join(out_dir, f"error_vs_{axis}.png")
            plot_against_axis(spec, rows, axis, path)
            written.append(path)
    return written
