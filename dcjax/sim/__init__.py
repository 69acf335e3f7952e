"""The simulator: the clock, the one closed loop, and the builder of compiled batch programs.

- `clock`: the static SimConfig and every seconds ↔ ticks conversion (host side).
- `closed_loop`: the `lax.scan` rollout that owns time.
- `runner`: jit, vmap, shard, pad and chunk a batch of rollouts; JAX's process configuration.
- `api`: the validated entry points `simulate`, `simulate_trace`, `rollout_batch`.
- `validation`: boundary checks of vehicles, controllers and trajectories.
- `sizing`: how many rollouts a request makes and how much memory they take.
- `baseline_numpy`: the same closed loop in NumPy, an independent implementation.
"""
