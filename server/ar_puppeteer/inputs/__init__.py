"""Operator input: the one event validator (`events.py`), the `InputDevice` interface
(`base.py`) and its three implementations: `viser_ui.py`, `xr/` (headset), `zenoh_input.py`."""
