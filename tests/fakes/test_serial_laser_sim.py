"""The serial laser simulator seen from outside: raw lines on its pty, no cellctl driver."""

from __future__ import annotations

import os
import select
import termios
import time
import tty

import pytest

from cellctl.core.errors import CellError
from cellctl.runtime.config import load_config
from fakes.serial_laser_sim import SerialLaserSimulator, _garble, main
from fakes.world import SimWorld


@pytest.fixture
def link(tmp_path):
    return tmp_path / "dev" / "laser"


@pytest.fixture
def world():
    config = load_config(None).config
    return SimWorld.build(config.sim)


@pytest.fixture
def sim(link, world):
    config = load_config(None, [f'devices.laser_source="serial://{link}?baud=57600"']).config
    s = SerialLaserSimulator(config, world)
    s.start()
    yield s
    s.stop()


@pytest.fixture
def line(sim):
    fd = os.open(sim.path, os.O_RDWR | os.O_NOCTTY)
    tty.setraw(fd)
    yield fd
    os.close(fd)


def ask(fd: int, text: str, timeout: float = 1.0) -> bytes:
    termios.tcflush(fd, termios.TCIFLUSH)
    os.write(fd, text.encode() + b"\r")
    out = b""
    deadline = time.monotonic() + timeout
    while b"\r" not in out and time.monotonic() < deadline:
        ready, _, _ = select.select([fd], [], [], 0.05)
        if ready:
            out += os.read(fd, 256)
    return out


def test_a_link_to_a_pty_appears_at_the_configured_path(sim, link):
    assert link.is_symlink()
    assert os.readlink(link).startswith("/dev/pts/")


def test_it_answers_the_command_set(sim, line):
    assert ask(line, "STA") == b"STA: 0\r"
    assert ask(line, "SDC 42.5") == b"SDC: 42.5\r"
    assert ask(line, "RCS") == b"RCS: 42.5\r"
    assert ask(line, "EMON") == b"EMON\r"
    assert ask(line, "ABN") == b"ABN\r"
    assert ask(line, "STA") == b"STA: 260\r"  # emission (bit 2) and aiming beam (bit 8): no enclosure, chain closed
    assert ask(line, "ROP") == b"ROP: 42.5\r"
    assert ask(line, "EMOFF") == b"EMOFF\r"
    assert ask(line, "ROP") == b"ROP: Off\r"
    assert ask(line, "SDC 120") == b"ERR: set-point 120.0 out of range\r"
    assert ask(line, "HELLO") == b"ERR: unknown command HELLO\r"


def test_faults(sim, line):
    sim.inject("source_no_reply")
    assert ask(line, "STA", timeout=0.2) == b""
    sim.faults.clear()
    sim.inject("source_garbled")
    reply = ask(line, "STA")
    assert reply.endswith(b"\r") and reply != b"STA: 0\r" and b"\r" not in reply[:-1]
    sim.faults.clear()
    ask(line, "EMON")
    sim.inject("source_fault")
    assert ask(line, "STA") == b"STA: 8\r"  # fault bit 3, emission latched off
    assert ask(line, "EMON").startswith(b"ERR: ")


def test_unplugging_removes_the_link_until_the_fault_ends(sim, link):
    sim.inject("source_unplugged")
    deadline = time.monotonic() + 2.0
    while link.exists() and time.monotonic() < deadline:
        time.sleep(0.005)
    assert not link.exists()
    sim.faults.clear()
    deadline = time.monotonic() + 2.0
    while not link.exists() and time.monotonic() < deadline:
        time.sleep(0.005)
    assert link.is_symlink()


def test_stop_is_idempotent_and_removes_the_link(sim, link):
    sim.stop()
    sim.stop()
    assert not link.exists() and not link.is_symlink()


def test_it_never_replaces_a_real_file(tmp_path, world):
    real = tmp_path / "ttyUSB0"
    real.write_text("not a link")
    config = load_config(None, [f'devices.laser_source="serial://{real}"']).config
    s = SerialLaserSimulator(config, world)
    with pytest.raises(CellError, match="exists and is not a link"):
        s.start()
    s.stop()
    assert real.read_text() == "not a link"


def test_garbling_never_makes_a_terminator():
    data = bytes(range(32, 127)) * 2
    assert b"\r" not in _garble(data, b"\r") and len(_garble(data, b"\r")) == len(data)


def test_help_exits_cleanly(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    assert "--link" in capsys.readouterr().out
