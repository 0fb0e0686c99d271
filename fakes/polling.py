"""Polling for a condition in tests and simulations: the cell's threads report by state, not by
callbacks, so a caller waits until what it looks for is true."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any


def wait_for(pred: Callable[[], Any], timeout: float = 10.0, step: float = 0.001) -> bool:
    """True as soon as ``pred()`` is truthy, False if it is not within ``timeout`` seconds."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(step)
    return bool(pred())
