# %% [markdown]
# # Tune the compensation by gradient descent
# Comb. DC's lead times (Λ_f, Δ_f, Δ_η as `lead_f_xy`, `lead_f_z`, `lead_eta`) tuned with
# Adam on the tracking RMSE of a small batch of paths, on a plant three times slower than the
# preset's, and scored on held-out paths.

# %%
import dcjax

dcjax.configure_jax()
result = dcjax.tune({
    "vehicle": "crazyflie", "controller": "comb_dc", "duration": 4.2,
    "free": ["lead_f_xy", "lead_f_z", "lead_eta"],
    "plant": {"delay_scale": 3.0},             # Δ_f, Δ_η and 1/λ_η three times the preset's
    "train": {"trajectories": ["circle", "figure8"], "size_scale": [0.6], "speed_scale": [1.0]},
    "test": {"trajectories": ["figure8"], "size_scale": [0.75], "speed_scale": [0.9]},
    "optimizer": {"learning_rate": 0.1, "iterations": 6},
})
print("lead times, ms:", {k: round(v * 1e3, 1) for k, v in result.final_lead_times.items()})
for split in ("train", "test"):
    print(f"{split} RMSE {result.initial_rmse_m[split] * 100:.2f} → "
          f"{result.final_rmse_m[split] * 100:.2f} cm (known-plant compensation: "
          f"{result.known_plant_rmse_m[split] * 100:.2f} cm)")
