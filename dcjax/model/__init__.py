"""The model: one vehicle, no batch axis, written like the chapter (docs/model.md).

The control hierarchy of the chapter's Fig. 5.1, top to bottom; imports point down it only.

- `trajectory`: the reference paths (circle, figure-∞) and their derivatives.
- `controllers`: each Table 5.2 controller's parameter pytree.
- `flatness`: the differential-flatness feed-forward (desired rotation, body rates and their rates).
- `position`: the position loop and its forward prediction (eq. 5.14).
- `attitude`: the attitude loop (desired torque).
- `rate`: the rate loop of the cascaded PID.
- `mixer`: thrust allocation and its forward prediction (eq. 5.17).
- `delay`: ring-buffer delay lines and the delay split into whole and fractional ticks.
- `motors`: the first-order motor response (eq. 5.6).
- `dynamics`: the rigid body and its integrators.
- `vehicle`: the vehicle's parameter pytree, its presets, allocation and the delay-scale rule.
- `rotation`, `lanes`: quaternion and 3-vector arithmetic.
"""
