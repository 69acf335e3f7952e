"""The `dcjax` commands, on top of the model, the simulator and the identification.

- `cli`: the command line; the only place that configures JAX for a run.
- `config`: the one vocabulary of config keys (ranges, paths, vehicles, SimConfig keys).
- `outputs`: provenance, JSON and TOML files, the progress reporter and the plotting setup.
- `vehicle_file`: vehicle files (read, write, check).
- `reproduce`, `sweep`, `tune`, `margin`, `identify`, `bench`: one module per command, with
  its plots beside it (`*_plots`).
"""
