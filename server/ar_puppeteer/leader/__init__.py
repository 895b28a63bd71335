"""The leader process: owner loop (`pipeline.Leader`), input events, status, viser UI, zenoh I/O.

Submodules are imported on use so the XR server or a test can take `events` without viser.
"""
