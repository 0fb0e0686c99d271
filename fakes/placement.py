"""Where the protocol simulators of one simulated cell listen, so that several run side by side.

ur-rtde always connects to the same ports (30004, 29999, 30001-30003), so an emulated UR controller
can share no address with another: each takes a free loopback address of its own (127.0.0.x; every
address in 127.0.0.0/8 is loopback on Linux). The Modbus simulator of the same cell listens on a
free port of that address, and the laser source's pty is linked in a private folder. The drivers
are told where through their URLs (``device_urls``): the config's URLs give the scheme and the
query (unit ids, baud rate), the simulators the host, port and path.
"""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit, urlunsplit


def with_host(url: str, host: str, port: int | None = None) -> str:
    """``url`` with its host (and, given, its port) replaced; user info, path and query kept."""
    parts = urlsplit(url)
    netloc = host if port is None else f"{host}:{port}"
    return urlunsplit((parts.scheme, netloc, parts.path, parts.query, parts.fragment))


def with_path(url: str, path: str | Path) -> str:
    """A ``serial://`` style URL naming ``path`` instead, with its query kept."""
    parts = urlsplit(url)
    return urlunsplit((parts.scheme or "serial", "", str(path), parts.query, ""))


class PrivateFolder:
    """A 0700 temporary folder that lives as long as the simulators (a "server" that stops last)."""

    def __init__(self, prefix: str = "cellctl-sim-"):
        self.path = Path(tempfile.mkdtemp(prefix=prefix))
        self.faults = None

    def start(self) -> None:
        pass

    def stop(self) -> None:
        shutil.rmtree(self.path, ignore_errors=True)

    def urls(self) -> dict[str, str]:
        return {}


def device_urls(servers: list[Any]) -> dict[str, str]:
    """Device kind -> the URL that reaches its simulator, for every simulator started."""
    urls: dict[str, str] = {}
    for server in servers:
        urls.update(getattr(server, "urls", dict)())
    return urls
