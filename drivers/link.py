"""Link logic every driver shares, written once: reconnect back-off, and the deadline executor that
keeps a caller from waiting on a link longer than its budget.

- ``Backoff`` / ``Reconnect``: a link that went down is tried again after ``backoff_min``, each
  failed attempt doubling the wait up to ``backoff_max``; a success resets it. Calls made while
  waiting fail fast (the Modbus and serial links), or a background loop sleeps the delays (the UR
  driver's reconnect thread).
- ``DeadlineExecutor``: work for a link runs on the one thread that owns it and the caller waits
  at most its budget. A call that cannot be cancelled when its budget runs out (a C++ call in
  flight) is left to finish; the executor then counts as wedged and refuses calls at once until
  that call returns. ``ThreadExecutor`` runs plain callables on a thread of its own (ur-rtde),
  ``LoopExecutor`` coroutines on an asyncio loop of its own (pymodbus).
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import queue
import threading
import time
from collections.abc import Awaitable, Callable
from contextlib import suppress
from typing import Any, TypeVar

import structlog

from cellctl.core.errors import DeviceTimeout, DeviceUnavailable

T = TypeVar("T")
_log = structlog.get_logger(__name__)


# --- back-off -------------------------------------------------------------------------------------


class Backoff:
    """Delays that double from ``minimum`` up to ``maximum``."""

    def __init__(self, minimum: float, maximum: float) -> None:
        if minimum > maximum:
            raise ValueError(f"backoff_min ({minimum}) must not exceed backoff_max ({maximum})")
        self.minimum, self.maximum = minimum, maximum
        self._delay = minimum

    def next(self, at_least: float = 0.0) -> float:
        """The delay to wait now (not less than ``at_least``); the one after it doubles."""
        delay = max(self._delay, at_least)
        self._delay = min(delay * 2, self.maximum)
        return delay

    def reset(self) -> None:
        self._delay = self.minimum


class Reconnect:
    """When a link that is down may be tried again, and why it is down (None while it is up)."""

    def __init__(self, backoff_min: float, backoff_max: float) -> None:
        self.backoff = Backoff(backoff_min, backoff_max)
        self.why_down: str | None = None
        self.next_attempt = 0.0

    def failed(self, why: str) -> bool:
        """The link went down or an attempt failed; True the first time (the moment to log it)."""
        first = self.why_down is None
        self.why_down = why
        self.next_attempt = time.monotonic() + self.backoff.next()
        return first

    def succeeded(self) -> bool:
        """The link is up; True if it was down (the moment to log it)."""
        was_down = self.why_down is not None
        self.why_down = None
        self.backoff.reset()
        return was_down

    def wait_left(self) -> float:
        """Seconds before the next attempt is allowed (<= 0: now)."""
        return self.next_attempt - time.monotonic()

    def try_now(self) -> None:
        """Allow the next attempt at once, back-off or not (connect, and the last step at close)."""
        self.next_attempt = 0.0


# --- deadline executors ---------------------------------------------------------------------------


class DeadlineMissed(DeviceTimeout):
    """A call did not return within its budget."""


class Wedged(DeviceUnavailable):
    """An earlier call is still running past its deadline: calls fail fast until it returns."""


class DeadlineExecutor:
    """What both executors share: waiting a bounded time, and the wedged state."""

    def __init__(self, name: str, device: str = "", stuck_note: str = "") -> None:
        self.name = name
        self.device = device
        self.stuck_note = stuck_note  # appended to the Wedged message: when the stuck call gives up
        self.wedged_since: float | None = None

    def _refuse_if_wedged(self) -> None:
        since = self.wedged_since
        if since is not None:
            raise Wedged(f"an earlier call has been stuck for {time.monotonic() - since:.0f} s on a lost link{self.stuck_note}",
                         device=self.device)

    def _wait(self, future: concurrent.futures.Future[T], budget: float, what: str) -> T:
        try:
            return future.result(budget)
        except concurrent.futures.TimeoutError:
            if not future.cancel():  # it is running and cannot be stopped: refuse calls until it returns
                self.wedged_since = time.monotonic()
            raise DeadlineMissed(f"{what}: no answer within {budget:.2f} s", device=self.device) from None
        except concurrent.futures.CancelledError:
            raise DeviceUnavailable(f"{what}: link closed while the call was in flight", device=self.device) from None

    def _returned(self) -> None:
        if self.wedged_since is not None:
            _log.warning("stuck call returned", executor=self.name, after_s=round(time.monotonic() - self.wedged_since, 1))
            self.wedged_since = None


class ThreadExecutor(DeadlineExecutor):
    """One thread that runs every call into a blocking client library (ur-rtde's rtde_control and
    rtde_io), so a caller waits at most its budget however long the library blocks."""

    def __init__(self, name: str, device: str = "", stuck_note: str = "") -> None:
        super().__init__(name, device, stuck_note)
        self._queue: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while True:
            item = self._queue.get()
            if item is None:
                return
            fn, args, future = item
            if not future.set_running_or_notify_cancel():
                continue
            try:
                future.set_result(fn(*args))
            except BaseException as exc:
                future.set_exception(exc)
            self._returned()

    def call(self, fn: Callable[..., T], args: tuple[Any, ...], budget: float, what: str = "call") -> T:
        """``fn(*args)`` on the executor's thread; DeadlineMissed past ``budget``, Wedged while an
        earlier call is stuck; whatever ``fn`` raises otherwise."""
        self._refuse_if_wedged()
        future: concurrent.futures.Future[T] = concurrent.futures.Future()
        self._queue.put((fn, args, future))
        return self._wait(future, budget, what)

    def then(self, fn: Callable[..., Any], *args: Any) -> None:
        """Run ``fn`` after whatever is in flight (disposal of a wedged session), then stop."""
        self._queue.put((fn, args, concurrent.futures.Future()))
        self._queue.put(None)

    def stop(self) -> bool:
        """Stop the thread; False if a stuck call keeps it (it stops once that call returns)."""
        self._queue.put(None)
        if self.wedged_since is not None:
            return False
        self._thread.join(5.0)
        return not self._thread.is_alive()


def run_loop(loop: asyncio.AbstractEventLoop) -> None:
    """Run ``loop`` in this thread until it is stopped, then cancel what is left and close it."""
    asyncio.set_event_loop(loop)
    try:
        loop.run_forever()
    finally:
        tasks = asyncio.all_tasks(loop)
        for task in tasks:
            task.cancel()
        loop.run_until_complete(asyncio.gather(*tasks, return_exceptions=True))
        loop.run_until_complete(loop.shutdown_asyncgens())
        loop.close()


class LoopExecutor(DeadlineExecutor):
    """An asyncio event loop on a thread of its own, started by ``start()`` and joined by
    ``close()``; ``submit`` runs a coroutine on it and waits at most its budget (a coroutine is
    cancelled at its budget, so this executor never wedges)."""

    def __init__(self, name: str, device: str = "") -> None:
        super().__init__(name, device)
        self._lifecycle = threading.Lock()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None

    @property
    def is_open(self) -> bool:
        return self._loop is not None

    def start(self) -> None:
        with self._lifecycle:
            if self._loop is None:
                loop = asyncio.new_event_loop()
                thread = threading.Thread(target=run_loop, args=(loop,), name=self.name, daemon=True)
                thread.start()
                self._loop, self._thread = loop, thread

    def close(self, last: Callable[[], Awaitable[Any]] | None = None, budget: float = 2.0) -> bool:
        """Run ``last()`` on the loop (within ``budget``), stop the loop and join its thread;
        False if it was not running."""
        with self._lifecycle:
            loop, thread = self._loop, self._thread
            self._loop = self._thread = None
        if loop is None or thread is None:
            return False
        if last is not None:
            with suppress(Exception):
                asyncio.run_coroutine_threadsafe(last(), loop).result(budget)  # type: ignore[arg-type]
        with suppress(RuntimeError):
            loop.call_soon_threadsafe(loop.stop)
        thread.join(5.0)
        return True

    def submit(self, coro: Awaitable[T], budget: float, what: str) -> T:
        loop = self._loop
        if loop is None:
            if asyncio.iscoroutine(coro):
                coro.close()
            raise DeviceUnavailable(f"{what}: not connected (connect() first)", device=self.device)
        try:
            future = asyncio.run_coroutine_threadsafe(coro, loop)  # type: ignore[arg-type]
        except RuntimeError:
            if asyncio.iscoroutine(coro):
                coro.close()
            raise DeviceUnavailable(f"{what}: link closed", device=self.device) from None
        return self._wait(future, budget, what)


def start_loop(boot: Callable[[], Awaitable[None]], name: str,
               timeout: float = 10.0) -> tuple[asyncio.AbstractEventLoop, threading.Thread, BaseException | None]:
    """An event loop in a daemon thread of its own that runs ``boot()`` first (a server's listen):
    (the loop, its thread, what ``boot`` raised, or a TimeoutError if it did not finish in time).
    The caller stops the loop (``call_soon_threadsafe(loop.stop)``) and joins the thread."""
    loop = asyncio.new_event_loop()
    ready = threading.Event()
    error: list[BaseException] = []

    async def booted() -> None:
        try:
            await boot()
        except BaseException as exc:  # reported to the caller
            error.append(exc)
        finally:
            ready.set()

    loop.call_soon(loop.create_task, booted())
    thread = threading.Thread(target=run_loop, args=(loop,), name=name, daemon=True)
    thread.start()
    if not ready.wait(timeout):
        return loop, thread, TimeoutError("timed out")
    return loop, thread, error[0] if error else None
