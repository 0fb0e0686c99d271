"""Refusals of the calibration and standoff functions, each naming what is wrong in one line."""

from __future__ import annotations

from cellctl.core.errors import CellError


class CalibrationError(CellError):
    """A calibration that cannot be solved or that fails its limits: the message says which pose,
    which residual and which limit."""


class RegistrationRefused(CellError):
    """A new scan that does not match the job's stored surface model well enough to move tiles by it."""
