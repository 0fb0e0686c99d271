"""A simulated cell with its HMI on a free loopback port, and clients of it, all in this process
(the daemon tests in tests/cellctl/test_daemon.py run the real thing as a subprocess)."""

from __future__ import annotations

import contextlib

import pytest

from cellctl.runtime.hmi.client import HmiClient
from cellctl.runtime.hmi.server import HmiServer


@pytest.fixture
def hmi_cell(sim_cell, free_port):
    """Factory: ``with hmi_cell(*overrides) as (cell, server, endpoint)``."""

    @contextlib.contextmanager
    def make(*overrides: str):
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        with sim_cell(f"hmi.listen=['{endpoint}']", *overrides) as cell:
            server = HmiServer.from_config(cell.supervisor, cell.loaded)
            server.start()
            try:
                yield cell, server, endpoint
            finally:
                server.close()

    return make


@pytest.fixture
def client():
    """Factory: ``with client(endpoint) as c`` gives an HmiClient connected to one endpoint."""

    def make(endpoint: str, **kw) -> HmiClient:
        return HmiClient.connect([endpoint], timeout=kw.pop("timeout", 3.0), **kw)

    return make
