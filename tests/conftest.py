"""Test configuration: the only place (with the CLI) that changes global JAX config.

x64 is enabled so the float64 checks (gradients against finite differences, the integrator
against solve_ivp) can run; float32 paths build every array with an explicit dtype, and a test
checks that a float32 rollout stays float32 with x64 on (no float64 creeping in).
"""

import os

os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=2")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
