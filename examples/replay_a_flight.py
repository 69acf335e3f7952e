# %% [markdown]
# # Replay a real flight from Python
#
# Re-fly the 4 s NanoBench excerpt shipped in `tests/data` (a Crazyflie 2.1 in the middle of
# a fast figure-eight, flown by the firmware's PID cascade) on the identified NanoBench plant,
# and plot the prediction against what Vicon saw. The excerpt starts in flight, so the
# controller's memory of the flight before it is unknown and the first second differs most;
# the whole logs replay within a few centimetres (docs/replay.md).

# %%
import os

import dcjax

here = os.path.dirname(os.path.abspath(__file__))
repo = os.path.dirname(here)
result = dcjax.replay({
    "vehicle": os.path.join(repo, "configs", "cf21_nanobench_plant.toml"),
    "controller": "from_log",          # the PID cascade: its log group updates in flight
    "logs": {"flights": [os.path.join(repo, "tests", "data",
                                      "nanobench_B3_figure8_fast_rep1_excerpt.csv")]},
})
flight = result.flights[0]
print(f"{flight.log}: flown by {flight.logged_controller}; segment {flight.segment_s[0]:.2f}–"
      f"{flight.segment_s[1]:.2f} s")
print(f"tracking RMSE measured {flight.measured_rmse_m:.3f} m, predicted "
      f"{flight.predicted_rmse_m:.3f} m (ratio {flight.ratio:.2f}); replay error "
      f"{flight.replay_error_m:.3f} m")

# %% [markdown]
# `write` makes the command's files: replay.json, replay.md and the flight's plot (top view,
# height and errors).

# %%
out = result.write(os.path.join(os.environ.get("DCJAX_EXAMPLES_OUT", here), "replay_a_flight"))
print(f"wrote {out}: {sorted(os.listdir(out))}")
