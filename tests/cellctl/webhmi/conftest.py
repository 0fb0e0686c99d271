"""Processes for the web HMI's tests: simulated cell daemons (`cellctl run`), `cellctl hmi`, and a
real browser (Debian's chromium driven by playwright; the test skips only when chromium is absent)."""

from __future__ import annotations

import os
import queue
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
# small frames, a quick simulated clock; tiles big enough to be few, each firing long enough to be
# caught firing (tile_time 6 s x time_scale 0.05 = 0.3 s); a slower monitor with a longer staleness,
# so a machine shared with a browser and other work does not trip the cell on a late reading
CELL = ["camera.width=320", "camera.height=240", "sim.time_scale=0.05", "laser.tile_size=0.08",
        "laser.tile_time=6", "plan.approval='operator'", "interlocks.rate=20", "interlocks.stale_after=0.5"]


class Daemon:
    """`cellctl run` on config/sim.toml in its own state directory, on a loopback port."""

    def __init__(self, tmp: Path, name: str, endpoint: str, overrides: list[str], state_dir: Path):
        self.name, self.endpoint, self.state_dir = name, endpoint, state_dir
        self.overrides = [*CELL, f"hmi.listen=['{endpoint}']", *overrides]
        self.log = tmp / f"{name}.log"
        self.starts = 0
        self.proc: subprocess.Popen | None = None

    def start(self) -> "Daemon":
        args = [sys.executable, "-m", "cellctl", "run"]
        for o in self.overrides:
            args += ["--set", o]
        env = dict(os.environ, STATE_DIRECTORY=str(self.state_dir))
        env.pop("NOTIFY_SOCKET", None)
        self.starts += 1
        with open(self.log, "a") as log:
            self.proc = subprocess.Popen(args, env=env, stdout=subprocess.DEVNULL, stderr=log)
        return self

    def wait_ready(self, timeout: float = 90.0) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.log.read_text().count('"cellctl ready"') >= self.starts:
                return
            if self.proc.poll() is not None:
                break
            time.sleep(0.05)
        raise AssertionError(f"{self.name} not ready; log:\n{self.log.read_text()[-3000:]}")

    @property
    def journal(self) -> Path:
        return self.state_dir / "journal.sqlite"

    def kill(self) -> None:
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(10)

    def stop(self) -> int:
        if self.proc is None or self.proc.poll() is not None:
            return self.proc.returncode if self.proc else 0
        self.proc.send_signal(signal.SIGTERM)
        try:
            return self.proc.wait(30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            return self.proc.wait(10)


class HmiProcess:
    """`cellctl hmi` on a free loopback port; ``url`` once it says where it serves."""

    def __init__(self, tmp: Path, *args: str):
        self.log = tmp / "hmi.log"
        self._err = open(self.log, "w")
        self.proc = subprocess.Popen([sys.executable, "-m", "cellctl", "hmi", "--listen", "127.0.0.1:0", *args],
                                     stdout=subprocess.PIPE, stderr=self._err, text=True)
        lines: queue.Queue = queue.Queue()
        threading.Thread(target=lambda: lines.put(self.proc.stdout.readline()), daemon=True).start()
        try:
            line = lines.get(timeout=90)
        except queue.Empty:
            line = ""
        if "serving http://" not in line:
            self.close()
            raise AssertionError(f"cellctl hmi did not start: {line!r}\n{self.log.read_text()[-3000:]}")
        self.url = line.split("serving ", 1)[1].split()[0]

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        self.proc.stdout.close()
        self._err.close()


@pytest.fixture
def daemons(tmp_path, free_port):
    """Factory: ``daemons(name, *overrides)`` gives a started Daemon; all stopped at the end."""
    made: list[Daemon] = []

    def make(name: str = "cell", *overrides: str) -> Daemon:
        d = Daemon(tmp_path, name, f"tcp/127.0.0.1:{free_port()}", list(overrides), tmp_path / f"state-{name}")
        made.append(d)
        return d.start()

    yield make
    for d in made:
        d.stop()


@pytest.fixture
def hmi(tmp_path):
    made: list[HmiProcess] = []

    def make(*args: str) -> HmiProcess:
        h = HmiProcess(tmp_path, *args)
        made.append(h)
        return h

    yield make
    for h in made:
        h.close()


@pytest.fixture
def browser():
    """A new page in headless chromium (Debian's, not a downloaded one)."""
    if CHROMIUM is None:
        pytest.skip("chromium is not installed (Debian: apt-get install chromium); .ci/run installs it")
    from playwright.sync_api import sync_playwright

    pw = sync_playwright().start()
    b = pw.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox", "--disable-gpu"])
    try:
        yield b
    finally:
        b.close()
        pw.stop()
