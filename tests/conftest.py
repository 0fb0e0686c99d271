"""Shared fixtures. Every test must leave no thread, socket or child process behind: a daemon
that leaks one per job is a daemon that dies after a week on the cell PC."""

from __future__ import annotations

import os
import threading
import time
from pathlib import Path

import pytest


def _socket_inodes() -> set[str]:
    out = set()
    for fd in os.listdir("/proc/self/fd"):
        try:
            target = os.readlink(f"/proc/self/fd/{fd}")
        except OSError:
            continue
        if target.startswith("socket:"):
            out.add(target)
    return out


def _children() -> set[int]:
    kids: set[int] = set()
    for task in os.listdir("/proc/self/task"):
        try:
            with open(f"/proc/self/task/{task}/children") as f:
                kids.update(int(p) for p in f.read().split())
        except OSError:
            continue
    return kids


@pytest.fixture(scope="session", autouse=True)
def _resource_tracker():
    """multiprocessing's resource tracker lives as long as the interpreter once anything spawns;
    start it up front so it is not counted against the first test that plans in a worker."""
    from multiprocessing import resource_tracker

    resource_tracker.ensure_running()
    yield


@pytest.fixture(autouse=True)
def no_leaks(_resource_tracker):
    threads = set(threading.enumerate())
    sockets = _socket_inodes()
    children = _children()
    yield
    deadline = time.monotonic() + 3.0
    while True:
        new_threads = [t for t in threading.enumerate() if t not in threads and t.is_alive()]
        new_sockets = _socket_inodes() - sockets
        new_children = _children() - children
        if not (new_threads or new_sockets or new_children) or time.monotonic() > deadline:
            break
        time.sleep(0.05)
    problems = []
    if new_threads:
        problems.append(f"threads left running: {[t.name for t in new_threads]}")
    if new_sockets:
        problems.append(f"{len(new_sockets)} socket(s) left open")
    if new_children:
        problems.append(f"child processes left: {sorted(new_children)}")
    if problems:
        pytest.fail("; ".join(problems), pytrace=False)


@pytest.fixture
def repo_root() -> Path:
    return Path(__file__).resolve().parent.parent


@pytest.fixture
def sim_config_path(repo_root: Path) -> Path:
    return repo_root / "config" / "sim.toml"


FAST = ["camera.width=320", "camera.height=240", "sim.time_scale=0", "interlocks.rate=400"]


@pytest.fixture
def fast_overrides() -> list[str]:
    """A simulated cell that runs as fast as it can: small frames, no waiting."""
    return list(FAST)


@pytest.fixture
def sim_cell(tmp_path, sim_config_path):
    """Factory: ``with sim_cell(*overrides) as cell`` gives a started simulated cell."""
    from cellctl.config import load_config
    from cellctl.sim import SimCell

    def make(*overrides: str, config: Path | None = None):
        loaded = load_config(config or sim_config_path, [*FAST, *overrides])
        return SimCell(loaded, tmp_path / "out")

    return make


def _free_port() -> int:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def free_port():
    """Factory for free loopback TCP ports, so tests never collide with a cell on 7447."""
    return _free_port
