"""The leader: the pure step (`teleop.py`), its owner loop (`loop.Leader`), the status snapshot
(`status.py`), its config, and the small network interface it needs (`link.py`).

Nothing here imports viser, zenoh or websockets (tests/test_imports.py): the zenoh side is
`transport/leader_link.py`, the input devices are under `inputs/`.
"""
