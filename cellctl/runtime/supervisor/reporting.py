"""Fault records and the reporter: what the safety path found, journaled and published off the
monitor thread, so the monitor never waits on a disk sync or a listener."""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from cellctl.core.errors import CellError
from cellctl.core.vocab import Cause, Reaction, State


@dataclass(frozen=True)
class FaultRecord:
    """One trip or fault: what it was, what was done, and how fast (from when it was detected)."""

    cause: Cause
    detail: str
    reaction: Reaction
    state_before: State
    state_after: State
    source: str  # monitor | job | sequencer
    detected: float  # time.monotonic() it was first seen
    emission_off: float  # time.monotonic() emission off was first commanded
    robot_stop: float  # and the robot stop
    causes: tuple[Cause, ...] = ()
    tile: int | None = None  # the tile being moved to, fired or finished, by its number
    ts: float = field(default_factory=time.time)

    @property
    def to_emission_off_s(self) -> float:
        return self.emission_off - self.detected

    @property
    def to_robot_stop_s(self) -> float:
        return self.robot_stop - self.detected

    def public(self) -> dict:
        """As the journal, the HMI and reports show it (no raw monotonic instants)."""
        return {"cause": str(self.cause), "causes": [str(c) for c in (self.causes or (self.cause,))],
                "detail": self.detail, "reaction": str(self.reaction), "state_before": self.state_before.label,
                "state_after": self.state_after.label, "source": self.source,
                "to_emission_off_s": self.to_emission_off_s, "to_robot_stop_s": self.to_robot_stop_s,
                "tile": self.tile, "ts": self.ts}

    def as_dict(self) -> dict:
        """Everything, monotonic instants included (benchmarks, the fault harness)."""
        d = self.public()
        d.update({"t_detected": self.detected, "t_emission_off": self.emission_off, "t_robot_stop": self.robot_stop})
        return d


class Interrupted(Exception):
    """The job cannot go on in the current state (stopping, aborting): leave the phase."""


class Fault(CellError):
    """A fault the sequencer found; its cause picks the configured reaction."""

    def __init__(self, cause: Cause, detail: str, detected: float | None = None):
        super().__init__(detail)
        self.cause = cause
        self.detected = detected  # time.monotonic() the job thread first saw it, when not just now


Listener = Callable[[str, dict], None]


class Reporter:
    """A FIFO of slow work (durable journal records, listeners) done off the monitor thread."""

    def __init__(self, on_error: Callable[[str, BaseException], None]):
        self._q: queue.Queue = queue.Queue()
        self._thread: threading.Thread | None = None
        self._on_error = on_error

    @property
    def thread(self) -> threading.Thread | None:
        return self._thread

    def start(self) -> None:
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="safety-reporter", daemon=True)
            self._thread.start()

    def submit(self, fn: Callable, *args) -> None:
        if self._thread is None:  # not running (before start, after stop): do it here
            self._call(fn, args)
        else:
            self._q.put((fn, args))

    def flush(self, timeout: float = 5.0) -> bool:
        if self._thread is None:
            return True
        done = threading.Event()
        self._q.put((done.set, ()))
        return done.wait(timeout)

    def stop(self) -> None:
        if self._thread is not None:
            self._q.put(None)
            self._thread.join(timeout=5.0)
            self._thread = None
        while True:  # whatever is left, in this thread
            try:
                item = self._q.get_nowait()
            except queue.Empty:
                break
            if item is not None:
                self._call(*item)

    def _run(self) -> None:
        while True:
            item = self._q.get()
            if item is None:
                return
            self._call(*item)

    def _call(self, fn: Callable, args: tuple) -> None:
        try:
            fn(*args)
        except Exception as exc:
            self._on_error("reporter", exc)

