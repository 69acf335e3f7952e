# %% [markdown]
# # Identify a plant from logs, then re-fly a flight on it
# Fit Δ_η, λ_η, the thrust scale, the flapping moment and drag to the 4 s NanoBench excerpt
# of a fast circle (shipped in `tests/data`), score the fit on the figure-eight excerpt, and
# replay that flight with the firmware's PID cascade on the plant just identified.

# %%
import os

import dcjax

data = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "tests", "data")
circle, figure8 = (os.path.join(data, f"nanobench_{n}_excerpt.csv")
                   for n in ("B2_circle_fast_rep1", "B3_figure8_fast_rep1"))
fit = dcjax.identify({
    "free": ["mixer_delay", "motor_gain", "thrust_scale", "flapping_moment", "drag_coeff"],
    "logs": {"train": [circle], "test": [figure8]}, "model": {"skip": 0.3},
    "fit": {"steps": 5, "grid": {"mixer_delay": {"start": 0.0, "stop": 0.02, "num": 3},
                                  "motor_time_constant": [0.03, 0.06]}}})
est = fit.estimates
print(f"Δ_η {est.mixer_delay * 1e3:.1f} ms, 1/λ_η {1e3 / est.motor_gain:.1f} ms, thrust scale "
      f"{est.thrust_scale:.3f}")

out = os.path.join(os.environ.get("DCJAX_EXAMPLES_OUT", "examples"), "identify_and_replay")
fit.write(out)                                   # identify.json, plant.toml, the plots
flight = dcjax.replay({"vehicle": os.path.join(out, "plant.toml"), "controller": "from_log",
                       "logs": {"flights": [figure8]}}).flights[0]
print(f"{flight.log}: measured RMSE {flight.measured_rmse_m:.3f} m, predicted "
      f"{flight.predicted_rmse_m:.3f} m (ratio {flight.ratio:.2f})")
