"""The notify protocol against a real unix datagram socket, as systemd listens on one."""

import os
import secrets
import socket
import tempfile
import time
from pathlib import Path

import pytest

from cellctl.runtime.notify import Notifier, watchdog_interval


@pytest.fixture
def listener():
    """A datagram socket bound to a short path (sun_path holds 108 bytes; tmp_path can be longer)."""
    folder = Path(tempfile.mkdtemp(prefix="cn-", dir="/tmp"))
    path = folder / "notify"
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(str(path))
    s.settimeout(2.0)
    yield s, str(path)
    s.close()
    path.unlink(missing_ok=True)
    folder.rmdir()


def test_each_message_is_one_datagram(listener):
    sock, path = listener
    n = Notifier(path)
    assert n.ready("Stopped, mode Production")
    assert sock.recv(4096) == b"READY=1\nSTATUS=Stopped, mode Production"
    assert n.watchdog()
    assert sock.recv(4096) == b"WATCHDOG=1"
    assert n.status("Execute\nsecond line")
    assert sock.recv(4096) == b"STATUS=Execute second line", "a newline would start a new field"
    assert n.stopping()
    assert sock.recv(4096) == b"STOPPING=1"


def test_abstract_socket_named_with_at():
    name = f"cellctl-test-{secrets.token_hex(4)}"
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as s:
        s.bind("\0" + name)
        s.settimeout(2.0)
        assert Notifier(f"@{name}").watchdog()
        assert s.recv(100) == b"WATCHDOG=1"


def test_from_env_and_no_socket_is_a_quiet_no_op(tmp_path):
    assert not Notifier.from_env({}).enabled
    assert Notifier.from_env({}).ready() is False
    assert Notifier.from_env({"NOTIFY_SOCKET": "/x"}).address == "/x"
    gone = Notifier(str(tmp_path / "nobody-listens"))
    assert gone.watchdog() is False and gone.watchdog() is False  # never raises


def test_watchdog_interval_is_half_of_watchdog_usec():
    assert watchdog_interval({"WATCHDOG_USEC": "10000000"}) == 5.0
    assert watchdog_interval({"WATCHDOG_USEC": "10000000", "WATCHDOG_PID": str(os.getpid())}) == 5.0
    assert watchdog_interval({"WATCHDOG_USEC": "10000000", "WATCHDOG_PID": "1"}) is None  # not for us
    assert watchdog_interval({}) is None
    assert watchdog_interval({"WATCHDOG_USEC": "garbage"}) is None
    assert watchdog_interval({"WATCHDOG_USEC": "0"}) is None


def test_a_reader_that_does_not_read_never_blocks_the_sender(listener):
    sock, path = listener
    n = Notifier(path)
    for i in range(10_000):  # until the socket's buffer is full
        t0 = time.monotonic()
        if not n.status(f"Execute, tile {i} " + "x" * 500):
            break
    else:
        pytest.fail("the receive buffer never filled")
    assert time.monotonic() - t0 < 1.0, "gave up after SEND_TIMEOUT, not never"
    assert sock.recv(4096).startswith(b"STATUS=Execute, tile 0 ")
