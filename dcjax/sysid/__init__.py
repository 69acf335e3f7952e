"""Identification from flight logs (docs/model.md §8).

- `flightlog`: reading logs into one FlightLog (NanoBench CSV, or a CSV through a column map).
- `shooting`: the multiple-shooting model of logged windows and its residuals.
- `fit`: the free parameters, the fit and its scores.
- `synthetic`: logs flown by the simulator, with a known truth.
"""
