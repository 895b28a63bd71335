"""The core: configuration, kinematics, dynamics, IK, grasp, virtual arm, safety gate, follower state.

Nothing under `core/` imports viser, zenoh or websockets, so every piece is testable with plain
values (tests/test_imports.py guards it).
"""
