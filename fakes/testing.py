"""Test and simulation helpers, in one place: the cell's threads report by state, not by callbacks,
so a caller waits until what it looks for is true, and shows that nothing happened by letting the
interlock monitor turn a number of times rather than by sleeping a guessed while."""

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


def monitor_turns(monitor, loops: int, timeout: float = 30.0) -> None:
    """Until the interlock monitor has completed ``loops`` more readings: enough of the cell's own
    time for anything that would happen to have happened, however busy the machine is."""
    target = monitor.loops + loops
    if not wait_for(lambda: monitor.loops >= target, timeout):
        raise AssertionError(f"the interlock monitor made {monitor.loops - target + loops} of {loops} loops in {timeout:g} s")
