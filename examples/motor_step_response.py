# %% [markdown]
# # The motors' step response with a transport delay
# A rotor command steps from a quarter to full thrust at t = 0 and arrives Δ_η later (what
# the delay line does); the first-order lag (5.6) follows it:
# η(t) = u + e^{-λ_η (t - Δ_η)}(η₀ - u), solved exactly over each physics step with the
# simulator's own `motor_response`.

# %%
import os

import jax.numpy as jnp
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

import dcjax  # noqa: E402
from dcjax.model.motors import motor_decay, motor_response  # noqa: E402

veh = dcjax.crazyflie()                      # λ_η = 20 1/s
dt, steps = 1e-3, 250
t = jnp.arange(1, steps + 1) * dt
fig, ax = plt.subplots(figsize=(6, 3.5))
for delay in (0.0, 0.02, 0.05):
    eta, out = 0.25, []
    for k in range(steps):
        command = 1.0 if k * dt >= delay else 0.25     # the command the motors see, held
        eta = motor_response(eta, command, motor_decay(veh.motor_gain, dt))
        out.append(float(eta))
    exact = jnp.where(t > delay, 1.0 - 0.75 * jnp.exp(-veh.motor_gain * (t - delay)), 0.25)
    print(f"Δ_η = {delay * 1e3:2.0f} ms: η(0.1 s) = {out[99]:.4f}, largest gap to the closed "
          f"form {float(jnp.max(jnp.abs(jnp.array(out) - exact))):.1e}")
    ax.plot(t * 1e3, out, label=f"Δ_η = {delay * 1e3:.0f} ms")
ax.set(xlabel="t (ms)", ylabel="rotor thrust / full", title="motor step response")
ax.legend()
fig.savefig(os.path.join(os.environ.get("DCJAX_EXAMPLES_OUT", "examples"),
                         "motor_step_response.png"), dpi=120, bbox_inches="tight")
