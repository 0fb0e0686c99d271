"""Commissioning and staying in focus: hand-eye calibration of the camera, focus and TCP calibration
of the laser, standoff checks with the end effector's distance sensors, and re-registration of a
re-clamped part. Pure functions over numpy arrays and small frozen dataclasses; no device I/O
(the supervisor sequences the devices, docs/calibration.md)."""
