# %% [markdown]
# # Tracking error against the actuation delay, to a plot
# One sweep: two controllers × seven values of Δ_η on the Crazyflie's figure-∞, flown as one
# batch; `to_pandas` gives the rows, and the plot is RMSE against Δ_η.

# %%
import os

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

import dcjax  # noqa: E402

dcjax.configure_jax()
result = dcjax.sweep({"vehicles": ["crazyflie"], "controllers": ["casc_pid", "comb_dc"],
                      "trajectories": ["figure8"], "duration": 4.2,
                      "grid": {"mixer_delay": [0.0, 0.005, 0.01, 0.015, 0.02, 0.025, 0.03]}})
rows = result.to_pandas()
print(rows[["controller", "mixer_delay", "rmse_m", "diverged"]].to_string(index=False))

fig, ax = plt.subplots(figsize=(6, 3.5))
for name, group in rows.groupby("controller"):
    ax.plot(group["mixer_delay"] * 1e3, group["rmse_m"] * 100, "o-",
            label=dcjax.CONTROLLER_LABELS[name])
ax.set(xlabel="Δ_η (ms)", ylabel="RMSE (cm)", yscale="log", title="figure-∞, Crazyflie")
ax.legend()
fig.savefig(os.path.join(os.environ.get("DCJAX_EXAMPLES_OUT", "examples"), "delay_sweep.png"),
            dpi=120, bbox_inches="tight")
