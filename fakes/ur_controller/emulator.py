"""``URControllerEmulator``: the handle ``cellctl sim`` and the tests hold on an emulated UR
controller that runs in a child process.

Why a child process: ur-rtde's constructors (``RTDEControlInterface(...)`` and friends) hold the
Python GIL while they wait for the controller's replies (pybind11 ``py::init`` without
``gil_scoped_release``), so a controller served by Python threads of the same process would never
answer: the client would wait forever. A real controller is another machine anyway.
"""

from __future__ import annotations

import json
import os
import select
import subprocess
import sys
import threading
import time
from typing import TYPE_CHECKING, Any

from cellctl.core.errors import CellError
from fakes.models.arm import ARM_FAULTS, RTDE_FAULTS
from fakes.ur_controller.app import settings_from_config
from fakes.ur_controller.model import Settings
from fakes.world import Faults, SimClock

if TYPE_CHECKING:
    from cellctl.runtime.config import CellConfig
    from fakes.world import SimWorld


EMULATOR_FAULTS: tuple[str, ...] = tuple(ARM_FAULTS) + tuple(RTDE_FAULTS)
"""The arm's faults, plus a link that goes silent instead of closing (a pulled cable)."""


class _ForwardingFaults(Faults):
    """The parent's record of injected faults; each change is also sent to the child, as absolute
    CLOCK_MONOTONIC instants (the clock is shared by every process on the machine)."""

    def __init__(self, clock: SimClock, owner: "URControllerEmulator"):
        super().__init__(clock, "robot", EMULATOR_FAULTS)
        self._owner = owner

    def inject(self, kind: str, at: float = 0.0, duration: float | None = None) -> None:
        super().inject(kind, at=at, duration=duration)
        with self._lock:
            f = self._faults[kind]
        self._owner._request({"cmd": "fault", "kind": kind, "start": f.start, "end": f.end})

    def clear(self, kind: str | None = None) -> None:
        super().clear(kind)
        if self._owner.running:
            self._owner._request({"cmd": "clear", "kind": kind})


class URControllerEmulator:
    """An emulated UR e-Series controller (RTDE 30004, dashboard 29999, script ports 30001-30003)
    on a free loopback address of its own (``host`` once started; ``host="127.0.0.5"`` asks for
    one). Keyword arguments override ``Settings`` fields (``host``, ``arm``, ``rate``,
    ``unlock_delay``, ``home_q``, ...)."""

    def __init__(self, config: "CellConfig", world: "SimWorld", **overrides: Any):
        self.config = config
        self.world = world
        self.settings: Settings = settings_from_config(config, **overrides)
        self.faults = _ForwardingFaults(world.clock, self)
        self._proc: subprocess.Popen[str] | None = None
        self._lock = threading.Lock()
        self._ids = 0
        self._host: str | None = None

    @property
    def host(self) -> str:
        """The address it listens on (chosen when it started, for ``host="auto"``)."""
        if self._host is None:
            raise CellError("emulated UR controller: not started, no address yet")
        return self._host

    def url(self, kind: str = "robot") -> str:
        """The driver URL that reaches it: the config's ``devices.robot`` with this host."""
        from fakes.placement import with_host

        if kind != "robot":
            raise KeyError(kind)
        url = str(self.config.devices.robot)
        return with_host(url if url.startswith("ur-rtde://") else "ur-rtde://127.0.0.1", self.host)

    def urls(self) -> dict[str, str]:
        return {"robot": self.url()}

    @property
    def running(self) -> bool:
        return self._proc is not None and self._proc.poll() is None

    def start(self, timeout: float = 60.0) -> None:
        """Start the child and wait for it to listen (a busy machine can take tens of seconds to
        import numpy in a new interpreter: the limit is generous, a child that fails says so at once)."""
        if self._proc is not None:
            return
        cmd = [sys.executable, "-m", "fakes.ur_controller", "--child", "--settings", json.dumps(self.settings.to_json()),
               "--log-level", os.environ.get("CELLCTL_UR_EMULATOR_LOG", "warning")]
        self._proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, bufsize=1)
        try:
            hello = self._readline(timeout)
        except BaseException:
            self.stop()
            raise
        if not hello.get("ready"):
            self.stop()
            raise CellError(f"emulated UR controller did not start: {hello.get('error', hello)}")
        self._host = hello.get("host") or self.settings.host

    def stop(self, timeout: float = 5.0) -> None:
        proc = self._proc
        if proc is None:
            return
        try:
            if proc.poll() is None:
                try:
                    self._request({"cmd": "stop"}, timeout=timeout)
                except (CellError, OSError, ValueError):
                    pass
                try:
                    proc.wait(timeout)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait(timeout)
        finally:
            for stream in (proc.stdin, proc.stdout):
                if stream is not None:
                    try:
                        stream.close()
                    except OSError:
                        pass
            self._proc = None
            self._host = None

    def inject(self, kind: str, at: float = 0.0, duration: float | None = None) -> None:
        self.faults.inject(kind, at=at, duration=duration)

    def set_analog(self, T_base_part: Any = None, override: dict[str, float | None] | None = None) -> None:
        """Move the part the analog distance sensors see, or force inputs (None: back to the sensor)."""
        self._request({"cmd": "analog", "T_base_part": None if T_base_part is None else [list(map(float, r)) for r in T_base_part],
                       "override": override or {}})

    def state(self) -> dict[str, Any]:
        """The emulated controller's own view (joint and TCP pose, modes, program, counters)."""
        return self._request({"cmd": "state"})["result"]

    def __enter__(self) -> "URControllerEmulator":
        self.start()
        return self

    def __exit__(self, *exc: Any) -> None:
        self.stop()

    # --- control channel ----------------------------------------------------------------------
    def _readline(self, timeout: float) -> dict[str, Any]:
        proc = self._proc
        if proc is None or proc.stdout is None:
            raise CellError("emulated UR controller is not running")
        ready, _, _ = select.select([proc.stdout], [], [], timeout)
        if not ready:
            raise CellError(f"emulated UR controller did not answer within {timeout:g} s")
        line = proc.stdout.readline()
        if not line:
            raise CellError(f"emulated UR controller exited (status {proc.poll()})")
        return json.loads(line)

    def _request(self, msg: dict[str, Any], timeout: float = 5.0) -> dict[str, Any]:
        with self._lock:
            proc = self._proc
            if proc is None or proc.stdin is None or proc.poll() is not None:
                raise CellError("emulated UR controller is not running")
            self._ids += 1
            msg = {**msg, "id": self._ids}
            proc.stdin.write(json.dumps(msg) + "\n")
            proc.stdin.flush()
            deadline = time.monotonic() + timeout
            while True:
                reply = self._readline(max(deadline - time.monotonic(), 0.0))
                if reply.get("id") == msg["id"]:
                    break
        if not reply.get("ok"):
            raise CellError(f"emulated UR controller: {reply.get('error')}")
        return reply
