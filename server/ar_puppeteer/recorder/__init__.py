"""Demonstration recording (LeRobot v3 datasets fed over zenoh) and episode replay."""
