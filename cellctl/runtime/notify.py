"""systemd's notify protocol in a few lines: one datagram per message to the AF_UNIX socket named by
``$NOTIFY_SOCKET`` (a leading ``@`` names an abstract socket), as sd_notify(3) does.

Sending never raises: a daemon that cannot tell systemd it is alive must still run the cell safely,
and systemd's own timeouts deal with a silent service.
"""

from __future__ import annotations

import os
import socket

from cellctl.runtime import log

_log = log.get(__name__)

SEND_TIMEOUT = 0.2  # seconds


class Notifier:
    """Talks to systemd when started by it (``$NOTIFY_SOCKET`` set); a no-op otherwise."""

    def __init__(self, address: str | None = None):
        self.address = address
        self._warned = False

    @classmethod
    def from_env(cls, environ: dict[str, str] | None = None) -> "Notifier":
        env = os.environ if environ is None else environ
        return cls(env.get("NOTIFY_SOCKET") or None)

    @property
    def enabled(self) -> bool:
        return bool(self.address)

    def notify(self, *fields: str) -> bool:
        """Send ``KEY=value`` fields in one datagram; True when it was delivered."""
        if not self.address:
            return False
        addr = "\0" + self.address[1:] if self.address.startswith("@") else self.address
        data = "\n".join(f.replace("\n", " ") for f in fields).encode()
        try:
            with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC) as s:
                s.settimeout(SEND_TIMEOUT)  # a reader that does not read must not hang the main loop
                s.connect(addr)
                s.sendall(data)
            return True
        except OSError as exc:
            if not self._warned:  # once: a missing socket would otherwise log at the watchdog rate
                _log.warning("cannot notify systemd", socket=self.address, error=str(exc))
                self._warned = True
            return False

    def ready(self, status: str | None = None) -> bool:
        return self.notify("READY=1", *([f"STATUS={status}"] if status else []))

    def status(self, text: str) -> bool:
        return self.notify(f"STATUS={text}")

    def watchdog(self) -> bool:
        return self.notify("WATCHDOG=1")

    def stopping(self, status: str | None = None) -> bool:
        return self.notify("STOPPING=1", *([f"STATUS={status}"] if status else []))


def watchdog_interval(environ: dict[str, str] | None = None) -> float | None:
    """Seconds between WATCHDOG=1 pings, half of ``$WATCHDOG_USEC``; None when systemd set no
    watchdog for this process (``$WATCHDOG_PID``, when set, must be ours)."""
    env = os.environ if environ is None else environ
    try:
        usec = int(env.get("WATCHDOG_USEC", ""))
    except ValueError:
        return None
    pid = env.get("WATCHDOG_PID")
    if usec <= 0 or (pid and pid != str(os.getpid())):
        return None
    return usec / 2e6
