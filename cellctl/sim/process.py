"""The simulated cell split in two processes, for fault runs that kill the daemon.

The parent process holds the simulated world (the fakes, with their ground truth) and serves their
methods on a Unix socket (:class:`WorldServer`). The daemon runs in a child process
(``python -m cellctl.sim.process``): a real :class:`~cellctl.runtime.supervisor.Supervisor` on its own journal,
whose devices are proxies that call the parent's fakes (:class:`RemoteDevices`), one connection per
thread so that the monitor never queues behind a slow capture. The child also answers the parent's
operator commands and status questions on a control connection.

So ``kill -9`` of the child is what it is on a real cell: the devices live on, the laser goes dark
only when the PLC misses cellctl's heartbeat, the robot stops on its watchdog, and a new daemon on
the same journal must find the tile that was firing and hold it in doubt.

The socket sits in a private (0700) temporary folder: it carries pickles, so only this user may
connect. Nothing here imports ``fakes``; the parent opens them through the driver registry.
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from multiprocessing.connection import Client, Connection
from pathlib import Path
from typing import Any

from cellctl.core.errors import CellError, DeviceUnavailable
from cellctl.runtime import log
from cellctl.runtime.supervisor.devices import DEVICE_KINDS

_log = log.get(__name__)


# --- parent side: the world ----------------------------------------------------------------------------
class WorldServer:
    """Serves the methods of ``devices`` (name -> object) to child processes."""

    def __init__(self, devices: dict[str, Any], folder: Path | None = None):
        self.devices = devices
        self._own_dir = folder is None
        self.folder = Path(tempfile.mkdtemp(prefix="cellctl-sim-")) if folder is None else Path(folder)
        os.chmod(self.folder, 0o700)
        self.path = str(self.folder / "world.sock")
        self._sock: socket.socket | None = None
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._conns: list[Connection] = []
        self._lock = threading.Lock()
        self.control: Connection | None = None
        self.control_pid: int | None = None
        self._control_ready = threading.Event()
        self.calls = 0
        # called as on_call(kind, method, result) on the serving thread after each device call and
        # before its reply goes back, so a fault run can act at a device event (a tile's fire())
        # while the daemon waits on that call, whatever the machine's load
        self.on_call: Any = None

    def start(self) -> None:
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        s.bind(self.path)
        s.listen(16)
        s.settimeout(0.1)
        self._sock = s
        t = threading.Thread(target=self._accept, name="sim-world-accept", daemon=True)
        t.start()
        self._threads.append(t)

    def stop(self) -> None:
        self._stop.set()
        for t in list(self._threads):
            t.join(timeout=5.0)
        self._threads.clear()
        with self._lock:
            conns, self._conns = self._conns, []
            control, self.control = self.control, None
        for c in conns + ([control] if control else []):
            try:
                c.close()
            except OSError:
                pass
        if self._sock is not None:
            self._sock.close()
            self._sock = None
        try:
            os.unlink(self.path)
        except OSError:
            pass
        if self._own_dir:
            try:
                os.rmdir(self.folder)
            except OSError:
                pass

    def wait_control(self, timeout: float) -> bool:
        return self._control_ready.wait(timeout)

    def drop_control(self) -> None:
        """Forget the control connection of a child that is gone."""
        with self._lock:
            control, self.control = self.control, None
            self._control_ready.clear()
        if control is not None:
            try:
                control.close()
            except OSError:
                pass

    def _accept(self) -> None:
        assert self._sock is not None
        while not self._stop.is_set():
            try:
                sock, _ = self._sock.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            sock.setblocking(True)
            conn = Connection(sock.detach())
            t = threading.Thread(target=self._serve, args=(conn,), name="sim-world-conn", daemon=True)
            with self._lock:
                self._conns.append(conn)
                self._threads = [x for x in self._threads if x.is_alive()]
                self._threads.append(t)
            t.start()

    def _serve(self, conn: Connection) -> None:
        try:
            while not self._stop.is_set():
                if not conn.poll(0.1):
                    continue
                msg = conn.recv()
                if msg[0] == "control":  # the child offers its control link: the parent talks on it now
                    with self._lock:
                        self._conns.remove(conn)
                        self.control, self.control_pid = conn, msg[1]
                    self._control_ready.set()
                    return
                _, kind, method, args, kwargs = msg
                result = self._call(kind, method, args, kwargs)
                hook = self.on_call
                if hook is not None:
                    try:
                        hook(kind, method, result)
                    except Exception:  # a broken observer must not take the device away
                        _log.exception("simulated cell: device call observer failed", call=f"{kind}.{method}")
                conn.send(result)
        except (EOFError, OSError):
            pass  # the child went away (killed, or closed its link)
        finally:
            with self._lock:
                if conn in self._conns:
                    self._conns.remove(conn)
                    try:
                        conn.close()
                    except OSError:
                        pass

    def _call(self, kind: str, method: str, args: tuple, kwargs: dict) -> tuple[str, Any]:
        self.calls += 1
        device = self.devices.get(kind)
        if device is None or method.startswith("_") or not callable(getattr(device, method, None)):
            return "err", CellError(f"simulated cell: no method {kind}.{method}")
        try:
            return "ok", getattr(device, method)(*args, **kwargs)
        except Exception as exc:
            try:
                import pickle

                pickle.dumps(exc)
                return "err", exc
            except Exception:
                return "err", CellError(f"{type(exc).__name__}: {exc}")


class SimDaemon:
    """Parent-side handle on the daemon child: start, ask, kill -9, start again on the same journal."""

    def __init__(self, server: WorldServer, config_path: Path, overrides: list[str], out_dir: Path,
                 journal_path: Path, log_path: Path):
        self.server = server
        self.config_path = config_path
        self.overrides = list(overrides)
        self.out_dir = out_dir
        self.journal_path = journal_path
        self.log_path = log_path
        self.proc: subprocess.Popen | None = None
        self._lock = threading.Lock()
        self.starts = 0

    def start(self, timeout: float = 120.0) -> float:
        """Start a child and wait until its supervisor runs; returns the seconds that took."""
        t0 = time.monotonic()
        cmd = [sys.executable, "-m", "cellctl.sim.process", "--socket", self.server.path, "--config",
               str(self.config_path), "--out", str(self.out_dir), "--journal", str(self.journal_path)]
        for o in self.overrides:
            cmd += ["--set", o]
        with open(self.log_path, "ab") as logf:
            self.proc = subprocess.Popen(cmd, stdout=logf, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        self.starts += 1
        while not self.server.wait_control(0.1):
            if self.proc.poll() is not None:
                self.proc = None
                raise CellError(f"the simulated daemon exited at start; see {self.log_path}: {self._log_tail()}")
            if time.monotonic() - t0 > timeout:
                self.kill()
                raise CellError(f"the simulated daemon did not start within {timeout:g} s; see {self.log_path}")
        return time.monotonic() - t0

    def _log_tail(self) -> str:
        try:
            return self.log_path.read_text(errors="replace").strip().splitlines()[-1][-300:]
        except (OSError, IndexError):
            return ""

    @property
    def pid(self) -> int | None:
        return self.proc.pid if self.proc else None

    def call(self, op: str, timeout: float = 30.0, **kw) -> Any:
        with self._lock:
            conn = self.server.control
            if conn is None:
                raise CellError("the simulated daemon is not running")
            try:
                conn.send((op, kw))
                if not conn.poll(timeout):
                    raise CellError(f"the simulated daemon did not answer {op!r} within {timeout:g} s")
                status, value = conn.recv()
            except (EOFError, OSError) as exc:
                raise CellError(f"lost the simulated daemon: {exc}") from None
        if status != "ok":
            raise CellError(f"simulated daemon: {op}: {value}")
        return value

    def kill(self) -> float:
        """SIGKILL the child; returns the instant (time.monotonic()) the signal was sent."""
        t = time.monotonic()
        if self.proc is not None:
            try:
                os.kill(self.proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            self.proc.wait()
            self.proc = None
        self.server.drop_control()
        return t

    def stop(self, timeout: float = 20.0) -> int | None:
        """Ask the child to shut down cleanly (laser off, robot stop, journal closed); kill it if not."""
        if self.proc is None:
            return None
        try:
            self.call("shutdown", timeout=timeout)
        except CellError:
            pass
        try:
            rc = self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.kill()
            return -9
        self.proc = None
        self.server.drop_control()
        return rc


# --- child side: the daemon ----------------------------------------------------------------------------
class _Link:
    """One connection per calling thread to the parent's world."""

    def __init__(self, path: str):
        self.path = path
        self._local = threading.local()
        self._all: list[Connection] = []
        self._lock = threading.Lock()
        self.closed = False

    def _conn(self) -> Connection:
        c = getattr(self._local, "conn", None)
        if c is None:
            if self.closed:
                raise DeviceUnavailable("the simulated cell link is closed", device="sim")
            try:
                c = Client(self.path, family="AF_UNIX")
            except OSError as exc:
                raise DeviceUnavailable(f"cannot reach the simulated cell: {exc}", device="sim") from None
            self._local.conn = c
            with self._lock:
                self._all.append(c)
        return c

    def call(self, kind: str, method: str, args: tuple, kwargs: dict) -> Any:
        c = self._conn()
        t0 = time.monotonic()
        try:
            c.send(("call", kind, method, args, kwargs))
            status, value = c.recv()
            dt = time.monotonic() - t0
            if dt > 0.05:  # worth knowing when a fault run sees stale readings
                _log.warning("slow simulated device call", call=f"{kind}.{method}", ms=round(dt * 1000, 1),
                             thread=threading.current_thread().name)
        except (EOFError, OSError) as exc:
            self._local.conn = None
            raise DeviceUnavailable(f"lost the simulated cell: {exc}", device=kind) from None
        if status == "ok":
            return value
        raise value

    def close(self) -> None:
        self.closed = True
        with self._lock:
            conns, self._all = self._all, []
        for c in conns:
            try:
                c.close()
            except OSError:
                pass


class RemoteDevice:
    def __init__(self, link: _Link, kind: str):
        self._link = link
        self._kind = kind

    def __getattr__(self, name: str):
        if name.startswith("_"):
            raise AttributeError(name)

        def call(*args, **kwargs):
            return self._link.call(self._kind, name, args, kwargs)

        call.__qualname__ = f"{self._kind}.{name}"
        return call


class RemoteDevices:
    """What :class:`~cellctl.runtime.supervisor.Devices` is, over the link to the parent's fakes."""

    def __init__(self, path: str):
        self.link = _Link(path)
        for kind in DEVICE_KINDS:
            setattr(self, kind, RemoteDevice(self.link, kind))
        self.connected = False

    def connect(self) -> None:
        for kind in DEVICE_KINDS:
            getattr(self, kind).connect()
        self.connected = True

    def close(self) -> None:
        for kind in reversed(DEVICE_KINDS):
            try:
                getattr(self, kind).close()
            except Exception:
                pass
        self.connected = False


def _serve_control(sup, journal, conn: Connection) -> None:
    """Answer the parent's questions until it says shutdown or goes away."""
    while True:
        try:
            if not conn.poll(0.5):
                continue
            op, kw = conn.recv()
        except (EOFError, OSError):
            return
        try:
            if op == "shutdown":
                conn.send(("ok", None))
                return
            value = _control_op(sup, journal, op, kw)
            conn.send(("ok", value))
        except (EOFError, OSError):
            return
        except Exception as exc:
            try:
                conn.send(("err", f"{type(exc).__name__}: {exc}"))
            except (EOFError, OSError):
                return


def _control_op(sup, journal, op: str, kw: dict) -> Any:
    if op == "command":
        return sup.run_command(kw["name"], kw.get("args") or {}, operator=kw.get("operator", "fault-run"))
    if op == "status":
        job = sup.job
        return {"state": sup.machine.state.label, "phase": job.phase if job else None, "job": job.id if job else None,
                "approved": job.approved if job else False, "progress": sup.progress(),
                "faults": len(sup.faults), "internal_errors": list(sup.internal_errors), "pid": os.getpid()}
    if op == "faults":
        return [dict(f) for f in sup.faults[kw.get("after", 0):]]
    if op == "tiles":
        job = sup.job
        if job is None:
            return []
        return [(t.seq, t.state, t.fired) for t in journal.tiles(job.id)]
    if op == "poses":
        job = sup.job
        return [list(t.pose) for t in job.plan.tiles] if job and job.plan else None
    if op == "report":
        sup.flush()
        return sup.report()
    if op == "events":
        job = sup.job
        kinds = kw.get("kinds")
        return [(e.id, e.ts, e.kind, e.message, e.data) for e in journal.events(job.id if job else None,
                                                                               after=kw.get("after", 0))
                if kinds is None or e.kind in kinds]
    if op == "flush":
        return sup.flush()
    raise CellError(f"unknown control operation {op!r}")


def _on_sigterm(*_: Any) -> None:
    raise KeyboardInterrupt


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m cellctl.sim.process", description=__doc__.splitlines()[0])
    ap.add_argument("--socket", required=True)
    ap.add_argument("--config", required=True)
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    ap.add_argument("--out", required=True)
    ap.add_argument("--journal", required=True)
    args = ap.parse_args(argv)

    from cellctl.runtime.config import load_config
    from cellctl.runtime.journal import Journal
    from cellctl.runtime.supervisor import Supervisor

    loaded = load_config(args.config, args.overrides)
    out = Path(args.out)
    log.configure("warning", "json", file=out / "cellctl-daemon.log")
    journal = Journal(args.journal)
    devices = RemoteDevices(args.socket)
    from fakes.world import SimClock

    # the devices are the parent's fakes: their world runs at sim.time_scale, and so does this cell
    sup = Supervisor(loaded, journal, out_dir=out, flat_out=True, clock=SimClock(loaded.config.sim.time_scale),
                     devices=devices)
    signal.signal(signal.SIGTERM, _on_sigterm)
    control = Client(args.socket, family="AF_UNIX")
    try:
        sup.start()
        control.send(("control", os.getpid()))
        _serve_control(sup, journal, control)
    except KeyboardInterrupt:
        pass
    finally:
        sup.shutdown("simulated daemon stopping")
        journal.close()
        devices.link.close()
        control.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
