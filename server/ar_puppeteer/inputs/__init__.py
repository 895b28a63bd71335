"""Operator input: the one event validator and the input paths (viser, WebXR, zenoh) that feed it."""
