# %% [markdown]
# # Getting started with dcjax
#
# One rollout and its trace, a batch over delays, the gradient of the tracking error with
# respect to a compensation lead (checked against finite differences), and one controller
# leaf changed. Run it as a script (`python examples/getting_started.py`) or open it as a
# notebook with jupytext; it writes `getting_started.png` beside it (or into
# `DCJAX_EXAMPLES_OUT`).

# %%
import dataclasses
import os

import jax
import numpy as np

import dcjax

jax.config.update("jax_enable_x64", True)    # the gradient check below runs in float64
dcjax.enable_compilation_cache()             # compiled programs kept across sessions

# %% [markdown]
# ## One rollout
# The chapter's Crazyflie flies the figure-∞ (a vertical lobe: it lives in the x–z plane) with
# the combined delay compensation, Comb. DC.

# %%
vehicle = dcjax.crazyflie()
ctrl = dcjax.comb_dc(vehicle)
path = dcjax.figure_eight()
config = dcjax.SimConfig(duration=4.2, mixer_delay_capacity=20)   # one period; Δ_η up to 37 ms

metrics, trace = dcjax.simulate_trace(vehicle, ctrl, path, config)
print(f"RMSE {metrics.rmse * 100:.2f} cm, max {metrics.max_err * 100:.2f} cm")

# %% [markdown]
# ## A batch over delays
# Stack pytrees along a leading axis: one compiled program flies them all, and new values
# never compile again.

# %%
delays = [0.002, 0.01, 0.02, 0.03]
vehicles = dcjax.stack([dcjax.crazyflie(mixer_delay=d) for d in delays])
batch = dcjax.rollout_batch(vehicles, dcjax.stack([ctrl] * len(delays)),
                            dcjax.stack([path] * len(delays)), config)
for d, rmse in zip(delays, batch.rmse):
    print(f"Δ_η = {d * 1e3:4.0f} ms: RMSE {rmse * 100:.2f} cm")

# %% [markdown]
# ## The gradient of the tracking error
# `dcjax.rollout` is the pure function underneath `simulate`: jit, vmap or differentiate it.
# Here d RMSE / d Δ_η of the mixer's compensation (5.17), against central differences, in
# float64 (`delay_read = "interpolate"` makes the rollout smooth in the delays).

# %%
config64 = dcjax.SimConfig(duration=1.05, dtype="float64", delay_read="interpolate")


def rmse_at(comp_delta_eta):
    lead = dataclasses.replace(ctrl, comp_delta_eta=comp_delta_eta)   # one leaf changed
    return dcjax.rollout(vehicle, lead, path, config64).rmse


at = np.float64(0.005)
grad = float(jax.jit(jax.jacfwd(rmse_at))(at))    # forward mode, jitted: one compile
value = jax.jit(rmse_at)
h = 1e-5
fd = float((value(at + h) - value(at - h)) / (2 * h))
print(f"d RMSE / d Δ_η: {grad:.6f} (autodiff), {fd:.6f} (central differences)")
assert abs(grad - fd) <= 1e-3 * abs(fd) + 1e-9

# %% [markdown]
# ## The trace, in the path's own plane

# %%
import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

fig, (side, err) = plt.subplots(1, 2, figsize=(10, 4))
side.plot(trace.pos_d[:, 0], trace.pos_d[:, 2], color="0.6", label="reference")
side.plot(trace.pos[:, 0], trace.pos[:, 2], color="C1", ls="--", label="Comb. DC")
side.set_xlabel("x (m)")
side.set_ylabel("z (m)")
side.set_aspect("equal")
side.legend(loc="upper center", fontsize=8)
side.set_title("figure-∞, side view")
err.plot(trace.t, np.linalg.norm(trace.pos - trace.pos_d, axis=1) * 100, color="C1")
err.set_xlabel("t (s)")
err.set_ylabel("position error (cm)")
err.grid(alpha=0.3)
fig.tight_layout()
out = os.path.join(os.environ.get("DCJAX_EXAMPLES_OUT", os.path.dirname(os.path.abspath(__file__))),
                   "getting_started.png")
fig.savefig(out, dpi=110)
print(f"wrote {out}")
