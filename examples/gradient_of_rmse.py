# %% [markdown]
# # The gradient of the tracking error
# d RMSE / d Δ_η of the mixer's compensation lead (5.17), forward mode and jitted: the first
# call compiles, later ones take milliseconds. Checked against central differences in float64.

# %%
import dataclasses
import time

import jax
import numpy as np

import dcjax

dcjax.configure_jax()
jax.config.update("jax_enable_x64", True)    # a float64 check of the float64 gradient
veh, path = dcjax.crazyflie(), dcjax.figure_eight()
ctrl = dcjax.comb_dc(veh)
config = dcjax.SimConfig(duration=2.1, dtype="float64", delay_read="interpolate")


def rmse(lead):
    return dcjax.rollout(veh, dataclasses.replace(ctrl, comp_delta_eta=lead), path, config).rmse


gradient, value = jax.jit(jax.jacfwd(rmse)), jax.jit(rmse)
for lead in (0.0, 0.005, 0.010):
    t0 = time.perf_counter()
    g = float(gradient(np.float64(lead)))
    took = time.perf_counter() - t0
    h = 1e-5
    fd = float((value(lead + h) - value(lead - h)) / (2 * h))
    print(f"lead {lead * 1e3:4.1f} ms: dRMSE/dlead {g:+.5f} (central differences {fd:+.5f}), "
          f"{took:.2f} s")
    assert abs(g - fd) <= 1e-3 * abs(fd) + 1e-9
