# %% [markdown]
# # The delay margin of a vehicle file
# How much more actuation delay Δ_η each controller tolerates on the identified NanoBench
# Crazyflie (`configs/cf21_nanobench_plant.toml`, a vehicle file) before its figure-∞ RMSE
# leaves a 5 cm budget: a coarse scan, then a bisection, all in batches.

# %%
import os

import dcjax

dcjax.configure_jax()
plant = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "configs",
                     "cf21_nanobench_plant.toml")
print(dcjax.load_vehicle(plant).mixer_delay, "s of Δ_η identified")
result = dcjax.margin(vehicles=[plant], controllers=["casc_pid", "comb_dc"],
                      trajectories=["figure8"], margins=["mixer_delay"], duration=4.2)
for record in result.records:
    print(f"{dcjax.CONTROLLER_LABELS[record.controller]:10s} nominal RMSE "
          f"{record.nominal_rmse_m * 100:.2f} cm; Δ_η up to {record.value * 1e3:.1f} ms "
          f"(to {record.resolution * 1e3:g} ms)")
