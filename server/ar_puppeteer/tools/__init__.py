"""Helpers for users and tests that are no part of a running teleoperation (network rehearsal)."""
