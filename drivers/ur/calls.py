"""Every call into rtde_control and rtde_io, on one thread with a deadline.

ur-rtde 1.6.5's ``sendCommand``, in flight when the controller drops the connection, waits on
cached state that no new data will change, for up to its 300 s execution timeout. So each call
runs on ``drivers.link.ThreadExecutor`` and its caller waits at most ``command_timeout`` (or the
call's own budget); a call left running past it makes the executor wedged, and every other call
fails fast until it returns (the Modbus links keep the same promise on their event-loop thread).

Some ur-rtde calls throw where others return False when sendCommand fails (a protective stop
arriving mid-call, a dropped link): both become a diagnosed CellError, worded by the session.

Also here: the quarantine of rtde_io objects whose link died (their destructor would abort the
process).
"""

from __future__ import annotations

import atexit
import ctypes
import threading
from collections.abc import Callable
from typing import Any

import structlog

from cellctl.core.errors import DeviceTimeout, DeviceUnavailable
from drivers.link import DeadlineMissed, ThreadExecutor, Wedged
from drivers.ur.codes import DEVICE

_log = structlog.get_logger(__name__)


class CallExecutor:
    """``command`` for a call that is a command (errors diagnosed), ``cached`` for a read of
    rtde_control's cached state (a default when it cannot be had)."""

    def __init__(self, command_timeout: float, on_deadline: Callable[[], None], diagnose: Callable[[str], Exception]):
        self.command_timeout = command_timeout
        self._on_deadline = on_deadline  # a call ran past its deadline: the link is presumed lost
        self._diagnose = diagnose  # why a call that raised failed, as the error to raise
        self._executor = ThreadExecutor("ur-rtde-calls", DEVICE, stuck_note=" (ur-rtde gives up after at most 300 s)")

    @property
    def wedged_since(self) -> float | None:
        return self._executor.wedged_since

    def command(self, what: str, fn: Callable[..., Any], *args: Any, budget: float | None = None) -> Any:
        budget = self.command_timeout if budget is None else budget
        try:
            return self._executor.call(fn, args, budget, what)
        except Wedged as exc:
            raise DeviceUnavailable(f"could not {what}: {_bare(exc)}", device=DEVICE) from None
        except DeadlineMissed:
            self._on_deadline()
            raise DeviceTimeout(f"could not {what}: ur-rtde did not return within {budget:g} s; the RTDE link is "
                                "presumed lost", device=DEVICE) from None
        except RuntimeError as exc:
            _log.warning("robot command failed", what=what, error=str(exc))
            raise self._diagnose(what) from None

    def cached(self, fn: Callable[[], Any], default: Any) -> Any:
        try:
            return self._executor.call(fn, (), 0.5)
        except (Wedged, DeadlineMissed, RuntimeError):
            return default

    def then(self, fn: Callable[..., Any], *args: Any) -> None:
        self._executor.then(fn, *args)

    def stop(self) -> bool:
        return self._executor.stop()


def _bare(exc: Exception) -> str:
    """A DeviceError's message without its device prefix."""
    text = str(exc)
    prefix = f"{DEVICE}: "
    return text[len(prefix):] if text.startswith(prefix) else text


# --- rtde_io objects that cannot be destroyed yet --------------------------------------------------

_QUARANTINE: list[Any] = []
_QUARANTINE_LOCK = threading.Lock()


def quarantine(obj: Any) -> None:
    """Keep an rtde_io object whose link is dead alive: destroying it would throw inside its C++
    destructor and abort the process (``std::terminate``). The extra reference keeps interpreter
    shutdown from freeing it too; ``release_quarantined`` frees it once its link works again."""
    with _QUARANTINE_LOCK:
        _QUARANTINE.append(obj)
    ctypes.pythonapi.Py_IncRef(ctypes.py_object(obj))
    _log.error("robot io quarantined", note="rtde_io object with a dead link kept alive until it can reconnect")


def quarantined() -> int:
    return len(_QUARANTINE)


def release_quarantined() -> int:
    """Reconnect and then free quarantined rtde_io objects whose controller answers again; returns
    how many are left. Called on every connect and at interpreter exit."""
    with _QUARANTINE_LOCK:
        for obj in list(_QUARANTINE):
            try:
                obj.reconnect()
                obj.disconnect()
            except RuntimeError:
                continue
            _QUARANTINE.remove(obj)
            ctypes.pythonapi.Py_DecRef(ctypes.py_object(obj))
        return len(_QUARANTINE)


atexit.register(release_quarantined)
