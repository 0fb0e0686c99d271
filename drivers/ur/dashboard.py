"""A client of the UR dashboard server (port 29999): one command line, one reply line, with
timeouts under the driver's control (ur-rtde's own dashboard client cannot be reached from Python).
The driver uses it for the remote-control check, unlocking protective stops, power-on after a
released e-stop, and stopping the program when the RTDE path is busy or gone."""

from __future__ import annotations

import re
import socket
import threading

from cellctl.core.errors import DeviceUnavailable
from drivers.ur.codes import DEVICE


class DashboardClient:
    def __init__(self, host: str, port: int, timeout: float):
        self.host, self.port, self.timeout = host, port, timeout
        self._sock: socket.socket | None = None
        self._buffer = b""
        self._lock = threading.Lock()
        self.version: tuple[int, ...] = ()

    def _connect_locked(self) -> None:
        self._close_locked()
        sock = socket.create_connection((self.host, self.port), timeout=self.timeout)
        sock.settimeout(self.timeout)
        self._sock, self._buffer = sock, b""
        greeting = self._readline_locked()
        if "dashboard" not in greeting.lower():
            raise OSError(f"unexpected dashboard greeting {greeting!r}")

    def _readline_locked(self) -> str:
        assert self._sock is not None
        while b"\n" not in self._buffer:
            chunk = self._sock.recv(4096)
            if not chunk:
                raise OSError("dashboard server closed the connection")
            self._buffer += chunk
        line, _, self._buffer = self._buffer.partition(b"\n")
        return line.decode("utf-8", errors="replace").strip()

    def _close_locked(self) -> None:
        if self._sock is not None:
            try:
                self._sock.close()
            except OSError:
                pass
        self._sock = None

    def connect(self) -> None:
        with self._lock:
            self._connect_locked()
        reply = self.ask("PolyscopeVersion")
        m = re.search(r"(\d+)\.(\d+)\.(\d+)", reply)
        self.version = tuple(int(g) for g in m.groups()) if m else ()

    def ask(self, command: str) -> str:
        """One command, one reply line; reconnects once if the connection went away."""
        with self._lock:
            for attempt in (0, 1):
                try:
                    if self._sock is None:
                        self._connect_locked()
                    assert self._sock is not None
                    self._sock.sendall(command.encode() + b"\n")
                    return self._readline_locked()
                except OSError as exc:
                    self._close_locked()
                    if attempt:
                        raise DeviceUnavailable(f"dashboard server {self.host}:{self.port}: {exc}", device=DEVICE) from None
        raise AssertionError("unreachable")

    def remote_control(self) -> bool | None:
        """None where the dashboard cannot tell (PolyScope before 5.6)."""
        if self.version and self.version < (5, 6):
            return None
        return self.ask("is in remote control").strip().lower() == "true"

    def close(self) -> None:
        with self._lock:
            self._close_locked()
