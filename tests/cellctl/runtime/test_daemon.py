"""`cellctl run` as systemd runs it: a subprocess on the simulated cell with a notify socket and a
state directory, driven over Zenoh from this process (a separate client process)."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cellctl.runtime.hmi.client import HmiClient, Publications
from cellctl.runtime.hmi.keys import COMMANDS, CellKeys
from cellctl.runtime.journal import ACTIVE_JOB_STATUSES, Journal

FAST = ["camera.width=320", "camera.height=240", "sim.time_scale=0.002"]


class NotifySocket:
    """What systemd listens on: a unix datagram socket, with the messages it got."""

    def __init__(self):
        self.dir = Path(tempfile.mkdtemp(prefix="cn-", dir="/tmp"))  # sun_path is short
        self.path = str(self.dir / "notify")
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(self.path)
        self.messages: list[tuple[float, str]] = []

    def wait(self, pred, timeout=30.0) -> str:
        deadline = time.monotonic() + timeout
        for _, m in self.messages:
            if pred(m):
                return m
        while time.monotonic() < deadline:
            self.sock.settimeout(max(0.01, deadline - time.monotonic()))
            try:
                m = self.sock.recv(65536).decode()
            except TimeoutError:
                break
            self.messages.append((time.monotonic(), m))
            if pred(m):
                return m
        raise AssertionError(f"no such notification; got {[m for _, m in self.messages][-8:]}")

    def drain(self) -> list[str]:
        """The messages that came since the last wait or drain."""
        new = []
        self.sock.settimeout(0.05)
        try:
            while True:
                new.append(self.sock.recv(65536).decode())
        except TimeoutError:
            pass
        self.messages += [(time.monotonic(), m) for m in new]
        return new

    def close(self):
        self.sock.close()
        Path(self.path).unlink(missing_ok=True)
        self.dir.rmdir()


class DaemonProcess:
    def __init__(self, tmp: Path, name: str, overrides: list[str], state_dir: Path, watchdog_usec: int | None = None):
        self.notify = NotifySocket()
        self.port = None
        self.log = tmp / f"{name}.log"
        env = dict(os.environ, NOTIFY_SOCKET=self.notify.path, STATE_DIRECTORY=str(state_dir))
        if watchdog_usec:
            env["WATCHDOG_USEC"] = str(watchdog_usec)
        args = [sys.executable, "-m", "cellctl", "run"]
        for o in overrides:
            args += ["--set", o]
        self.t0 = time.monotonic()
        with open(self.log, "w") as log:
            self.proc = subprocess.Popen(args, env=env, stdout=subprocess.DEVNULL, stderr=log)

    def wait_ready(self, timeout=30.0) -> str:
        try:
            return self.notify.wait(lambda m: m.startswith("READY=1"), timeout)
        except AssertionError:
            raise AssertionError(f"no READY=1; daemon log:\n{self.log.read_text()[-3000:]}") from None

    def stop(self, sig=signal.SIGTERM, timeout=30.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        try:
            return self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.send_signal(signal.SIGUSR1)  # its threads' stacks, into the log, for the report
            time.sleep(1.0)
            raise AssertionError(f"no exit {timeout:g} s after {sig.name}; log:\n{self.log.read_text()[-6000:]}") from None

    def close(self):
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(10)
        self.notify.close()


@pytest.fixture
def daemons(tmp_path, free_port):
    """Factory: ``daemons(*overrides, name=..., state_dir=...)`` starts `cellctl run`, returns it with
    ``.endpoint``; every one is stopped at the end."""
    started: list[DaemonProcess] = []

    def start(*overrides: str, name="cell", state_dir: Path | None = None, port: int | None = None,
              watchdog_usec: int | None = None) -> DaemonProcess:
        port = port or free_port()
        endpoint = f"tcp/127.0.0.1:{port}"
        d = DaemonProcess(tmp_path, name, [*FAST, f"hmi.listen=['{endpoint}']", *overrides],
                          state_dir or tmp_path / "state", watchdog_usec)
        d.endpoint = endpoint
        started.append(d)
        return d

    yield start
    for d in started:
        d.close()


def state_is(name):
    return lambda k, m: k == "state" and m.get("state") == name


@pytest.mark.slow  # 10 s; a job over Zenoh is also driven in tests/cellctl/runtime/hmi/test_server.py
def test_a_whole_job_driven_over_zenoh_with_hold_and_unhold(daemons, tmp_path):
    d = daemons("plan.approval='operator'", "sim.time_scale=0.01")
    ready = d.wait_ready()
    assert ready == "READY=1\nSTATUS=Stopped, mode Production"
    K = CellKeys("sim-1")
    with HmiClient.connect([d.endpoint], timeout=5.0) as c:
        inbox = Publications()
        c.watch(inbox, "sim-1")
        inbox.wait(lambda k, m: k == "alive" and m["alive"], 10)
        assert c.command("sim-1", "reset", operator="anna")["ok"]
        inbox.wait(state_is("Idle"), 10)
        job = c.command("sim-1", "load", {"job": {"name": "door panel"}}, "anna")["job"]
        assert c.command("sim-1", "start", operator="anna")["ok"]
        plan = inbox.wait(lambda k, m: k == "plan", 120)
        assert plan["job"] == job and Path(plan["files"]["plan"]).is_file()
        assert str(tmp_path / "state") in plan["files"]["plan"], "plans live in the state directory"
        assert c.get_bytes(K.plan_png)[:4] == b"\x89PNG"
        assert c.command("sim-1", "approve", operator="anna")["ok"]
        inbox.wait(lambda k, m: k == "progress" and m.get("phase") == "tiles" and m["tile"] >= 2, 60)
        held = c.command("sim-1", "hold", operator="anna")
        assert held["ok"], held
        inbox.wait(state_is("Held"), 30)
        at_hold = c.status("sim-1")[0]["progress"]
        assert 0 < at_hold["tile"] < at_hold["tiles"], "held mid-job"
        time.sleep(0.3)
        assert c.status("sim-1")[0]["progress"]["tile"] == at_hold["tile"], "nothing fires while Held"
        assert d.notify.wait(lambda m: m.startswith("STATUS=Held"), 5)
        assert c.command("sim-1", "unhold", operator="anna")["ok"]
        inbox.wait(state_is("Complete"), 120)
        final = c.request(K.journal_job(job))
        assert final["job"]["status"] == "complete" and final["tiles"] == {"done": at_hold["tiles"]}
        commands = [(e["data"]["operator"], e["data"]["command"]) for e in final["events"] if e["kind"] == "command"]
        assert commands == [("anna", c) for c in ("load", "start", "approve", "hold", "unhold")]
        inbox.wait(lambda k, m: k == "progress" and m.get("job") == job and m["tile"] == at_hold["tiles"], 10)
        inbox.drain()
        progress = [m["tile"] for k, m in inbox.seen if k == "progress" and m.get("job") == job]
        assert progress == sorted(progress) and progress[-1] == at_hold["tiles"] and len(set(progress)) > 5
    assert d.notify.wait(lambda m: m.startswith("STATUS=Complete"), 5)
    assert d.stop() == 0
    assert "STOPPING=1" in d.notify.wait(lambda m: m.startswith("STOPPING=1"), 5)


def test_sigterm_mid_job_stops_safely_and_the_job_resumes_after_a_restart(daemons, tmp_path):
    state = tmp_path / "state"
    d = daemons("sim.time_scale=0.02", "plan.approval='auto'", name="first")
    d.wait_ready()
    with HmiClient.connect([d.endpoint], timeout=5.0) as c:
        inbox = Publications()
        c.watch(inbox, "sim-1")
        c.command("sim-1", "reset", operator="anna")
        inbox.wait(state_is("Idle"), 10)
        job = c.command("sim-1", "load", {"job": {"name": "panel"}}, "anna")["job"]
        assert c.command("sim-1", "start", operator="anna")["ok"]
        inbox.wait(lambda k, m: k == "progress" and m.get("phase") == "tiles" and m["tile"] >= 3, 120)
        assert d.stop(signal.SIGTERM) == 0
        inbox.wait(lambda k, m: k == "alive" and m == {"cell": "sim-1", "alive": False}, 10)
    assert any(m.startswith("STOPPING=1") for m in d.notify.drain())

    journal = Journal(state / "journal.sqlite")
    try:
        rec = journal.job(job)
        tiles = journal.tiles(job)
        stop = [e for e in journal.events(job) if e.kind == "stop"]
    finally:
        journal.close()
    assert rec.status in ACTIVE_JOB_STATUSES, "the job is unfinished, not stopped or aborted"
    assert not any(t.state in ("firing", "moving", "settled") for t in tiles), [t.state for t in tiles]
    done = sum(t.state == "done" for t in tiles)
    assert 3 <= done < len(tiles)
    assert len(stop) == 1 and stop[0].data["reason"] == "SIGTERM"
    assert (stop[0].data["laser_emitting"], stop[0].data["source_emission"], stop[0].data["robot_moving"]) == (
        False, False, False)
    assert "emission off, robot stopped" in stop[0].message

    again = daemons("sim.time_scale=0.02", name="second", state_dir=state)
    again.wait_ready()
    with HmiClient.connect([again.endpoint], timeout=5.0) as c:
        inbox = Publications()
        c.watch(inbox, "sim-1")
        status = c.status("sim-1")[0]
        assert status["progress"]["job"] == job and status["progress"]["phase"] == "tiles", status
        assert status["progress"]["tile"] == done
        history = c.request(CellKeys("sim-1").journal_job(job))
        assert any(e["message"].startswith("job reopened") for e in history["events"])
        c.command("sim-1", "reset", operator="bo")
        inbox.wait(state_is("Idle"), 10)
        assert c.command("sim-1", "start", operator="bo")["ok"]
        for seq in history["in_doubt"]:  # a tile cut short by the stop: the operator decides
            inbox.wait(lambda k, m: k == "events" and m.get("kind") == "in_doubt", 30)
            assert c.command("sim-1", "decide", {"tile": seq, "decision": "refire"}, "bo")["ok"]
        inbox.wait(state_is("Complete"), 120)
        final = c.request(CellKeys("sim-1").journal_job(job))
        assert final["job"]["status"] == "complete" and final["tiles"] == {"done": len(tiles)}
    assert again.stop() == 0


def test_malformed_and_fuzzed_payloads_never_stop_the_daemon(daemons):
    d = daemons(watchdog_usec=400_000)
    d.wait_ready()
    K = CellKeys("sim-1")
    huge = json.dumps({"operator": "a", "job": {"name": "x" * 100_000}}).encode()
    with HmiClient.connect([d.endpoint], timeout=5.0) as c:
        cases = [
            (K.cmd("start"), b"\x00\x01 not json", "start: payload is not"),
            (K.cmd("decide"), b'{"operator": "a", "tile": [1], "decision": "skip"}', "decide: tile: must be an integer"),
            (K.cmd("reset"), b'{"operator": {"name": "a"}}', "reset: operator: must be a string"),
            (K.cmd("launch"), b'{"operator": "a"}', "unknown command 'launch'"),
            (K.cmd("load"), huge, f"load: payload of {len(huge)} bytes is over the limit of 65536 bytes"),
        ]
        for key, payload, expected in cases:
            reply = c.request(key, payload)
            assert reply["ok"] is False and reply["error"].startswith(expected), reply

        names = st.one_of(st.sampled_from(COMMANDS), st.text("abz_", min_size=1, max_size=6))
        bodies = st.one_of(st.binary(max_size=200), st.dictionaries(
            st.sampled_from(["operator", "job", "tile", "decision", "mode", "zz"]),
            st.one_of(st.none(), st.integers(), st.text(max_size=10), st.lists(st.integers(), max_size=3)),
            max_size=4).map(lambda v: json.dumps(v).encode()))

        @settings(max_examples=100, deadline=None, database=None,
                  suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
        @given(name=names, body=bodies)
        def one(name, body):
            [reply] = c.replies(K.cmd(name), body or None)
            assert isinstance(reply["ok"], bool) and (reply["ok"] or reply["error"])

        one()
        assert d.proc.poll() is None, "still running"
        assert c.status("sim-1")[0]["ok"]
        d.notify.drain()
        time.sleep(0.6)
        assert d.notify.drain().count("WATCHDOG=1") >= 1, "its loop still pings the watchdog"
    assert d.stop() == 0


@pytest.mark.slow  # 11 s; two cells on one network are also driven from one page in tests/cellctl/webhmi/test_browser.py
def test_two_cells_on_one_network_each_commanded_alone(daemons, tmp_path):
    a = daemons("cell.id='cell-a'", name="a", state_dir=tmp_path / "state-a")
    b = daemons("cell.id='cell-b'", f"hmi.connect=['{a.endpoint}']", name="b", state_dir=tmp_path / "state-b")
    a.wait_ready()
    b.wait_ready()
    with HmiClient.connect([a.endpoint], timeout=5.0) as hmi:  # connected to cell-a only
        inbox = Publications()
        hmi.watch(inbox)  # every cell
        for cell in ("cell-a", "cell-b"):
            inbox.wait(lambda k, m, cell=cell: k == "alive" and m == {"cell": cell, "alive": True}, 15)
        assert [s["cell"] for s in hmi.status()] == ["cell-a", "cell-b"]
        assert hmi.command("cell-b", "reset", operator="anna")["ok"]
        msg = inbox.wait(lambda k, m: k == "state" and m["state"] == "Idle", 10)
        assert msg["cell"] == "cell-b"
        states = {s["cell"]: s["state"] for s in hmi.status()}
        assert states == {"cell-a": "Stopped", "cell-b": "Idle"}, "only the cell addressed moved"
        # a separate client process, the integrator's way
        cli = [sys.executable, "-m", "cellctl", "ctl", "--connect", a.endpoint, "--operator", "bo"]
        r = subprocess.run([*cli, "--cell", "cell-a", "reset"], capture_output=True, text=True, timeout=60)
        assert r.returncode == 0 and json.loads(r.stdout)["cell"] == "cell-a", r.stderr
        r = subprocess.run([*cli, "--cell", "cell-a", "hold"], capture_output=True, text=True, timeout=60)
        assert r.returncode == 1 and json.loads(r.stdout)["error"] == "Hold refused: state is Idle"
        r = subprocess.run([*cli, "reset"], capture_output=True, text=True, timeout=60)
        assert r.returncode == 2 and "2 cells on this network (cell-a, cell-b): pick one with --cell" in r.stderr
        assert b.stop() == 0
        inbox.wait(lambda k, m: k == "alive" and m == {"cell": "cell-b", "alive": False}, 15)
        assert [s["cell"] for s in hmi.status()] == ["cell-a"]
    assert a.stop() == 0


def test_watchdog_pings_stop_when_a_supervisor_thread_dies(sim_config_path, fast_overrides, tmp_path, monkeypatch):
    """In this process, so the test can kill the interlock monitor and see the daemon give up."""
    from cellctl.runtime.config import load_config
    from cellctl.runtime.daemon import EXIT_UNHEALTHY, Daemon
    from cellctl.runtime.notify import Notifier
    from cellctl.sim.parts import parts_for

    monkeypatch.setenv("STATE_DIRECTORY", str(tmp_path / "state"))
    notify = NotifySocket()
    try:
        loaded = load_config(sim_config_path, [*fast_overrides, "hmi.enabled=false"])
        daemon = Daemon(loaded, parts=parts_for(loaded), notifier=Notifier(notify.path), environ={"WATCHDOG_USEC": "200000"})
        result = {}
        t = threading.Thread(target=lambda: result.update(code=daemon.run(install_signals=False)), name="daemon-under-test")
        t.start()
        notify.wait(lambda m: m.startswith("READY=1"), 30)
        time.sleep(0.6)
        assert notify.drain().count("WATCHDOG=1") >= 3
        daemon.supervisor.monitor.stop()  # the interlock monitor is gone: nobody watches the cell
        t.join(10)
        assert not t.is_alive() and result["code"] == EXIT_UNHEALTHY
        msgs = notify.drain()
        unhealthy = next(i for i, m in enumerate(msgs) if m.startswith("STATUS=unhealthy"))
        assert "interlock-monitor thread not running" in msgs[unhealthy]
        assert "WATCHDOG=1" not in msgs[unhealthy:], "no ping once unhealthy: systemd restarts it"
        journal = Journal(tmp_path / "state" / "journal.sqlite")
        try:
            [stop] = [e for e in journal.events(None) if e.kind == "stop"]
        finally:
            journal.close()
        assert stop.data["laser_emitting"] is False and "interlock-monitor" in stop.data["reason"]
    finally:
        notify.close()


def test_a_daemon_that_cannot_open_its_hmi_port_exits_and_says_why(sim_config_path, fast_overrides, tmp_path,
                                                                     monkeypatch, free_port):
    from cellctl.runtime.config import load_config
    from cellctl.runtime.daemon import EXIT_START_FAILED, Daemon
    from cellctl.runtime.notify import Notifier
    from cellctl.sim.parts import parts_for

    monkeypatch.setenv("STATE_DIRECTORY", str(tmp_path / "state"))
    notify = NotifySocket()
    port = free_port()
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as taken:
            taken.bind(("127.0.0.1", port))
            taken.listen()
            loaded = load_config(sim_config_path, [*fast_overrides, f"hmi.listen=['tcp/127.0.0.1:{port}']"])
            daemon = Daemon(loaded, parts=parts_for(loaded), notifier=Notifier(notify.path), environ={})
            assert daemon.run(install_signals=False) == EXIT_START_FAILED
        msgs = notify.drain()
        assert not any(m.startswith("READY=1") for m in msgs)
        assert any(m.startswith("STATUS=failed to start: HMI: cannot open the Zenoh session") for m in msgs), msgs
        assert daemon.supervisor.devices.connected is False, "devices closed again"
    finally:
        notify.close()
