"""The emulated controller's network side: RTDE (30004), dashboard (29999) and the script ports
(30001-30003), all served by one thread with a selector, plus the control tick at the robot's rate.

One thread and non-blocking sockets keep the emulator deterministic: inputs are applied in the
order they arrive, the control script and the arm advance once per tick, and each started RTDE
client gets its output recipes at the frequency it asked for (rounded to a divisor of the rate).
"""

from __future__ import annotations

import errno
import json
import random
import selectors
import socket
import struct
import time
from collections.abc import Callable
from typing import Any, TextIO

from structlog import get_logger

from fakes.ur_controller import protocol as p
from fakes.ur_controller.model import Controller, Settings

AUTO_FIRST = 10  # 127.0.0.1-9 are left to addresses people and tests choose themselves


def loopback_candidates() -> list[str]:
    """127.0.0.10 ... 127.0.0.254 (all loopback on Linux), from a random start so that emulators
    started at the same moment rarely try the same address first; the bind decides."""
    hosts = [f"127.0.0.{x}" for x in range(AUTO_FIRST, 255)]
    start = random.SystemRandom().randrange(len(hosts))
    return hosts[start:] + hosts[:start]

log = get_logger(__name__)

MAX_OUTBUF = 1 << 20  # drop data packages for a client that stops reading rather than grow forever
DASHBOARD_GREETING = "Connected: Universal Robots Dashboard Server\n"


class _Conn:
    def __init__(self, loop: "Loop", sock: socket.socket, kind: str, port: int):
        self.loop, self.sock, self.kind, self.port = loop, sock, kind, port
        self.inbuf = bytearray()
        self.outbuf = bytearray()
        self.closed = False
        self.id = loop.next_id()

    def send(self, data: bytes, droppable: bool = False) -> None:
        if self.closed:
            return
        if droppable and len(self.outbuf) > MAX_OUTBUF:
            return
        if not self.outbuf and not self.loop._silent:
            try:
                n = self.sock.send(data)
            except BlockingIOError:
                n = 0
            except OSError:
                self.close()
                return
            data = data[n:]
        if data:
            self.outbuf += data
            self.loop.want_write(self, True)

    def flush(self) -> None:
        try:
            n = self.sock.send(self.outbuf)
        except BlockingIOError:
            return
        except OSError:
            self.close()
            return
        del self.outbuf[:n]
        if not self.outbuf:
            self.loop.want_write(self, False)

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        self.loop.forget(self)
        try:
            self.sock.close()
        except OSError:
            pass
        self.on_close()

    def on_close(self) -> None:
        pass

    def on_data(self, data: bytes) -> None:
        raise NotImplementedError


class _RTDEConn(_Conn):
    def __init__(self, *a: Any):
        super().__init__(*a)
        self.protocol_version = 1
        self.outputs: dict[int, p.Recipe] = {}
        self.inputs: dict[int, p.Recipe] = {}
        self.started = False

    def on_data(self, data: bytes) -> None:
        self.inbuf += data
        try:
            frames = p.parse_frames(self.inbuf)
        except ValueError as exc:
            log.warning("emulator rtde bad frame", error=str(exc))
            self.close()
            return
        for command, body in frames:
            self.handle(command, body)
            if self.closed:
                return

    def handle(self, command: int, body: bytes) -> None:
        ctl = self.loop.controller
        if command == p.REQUEST_PROTOCOL_VERSION:
            version = int.from_bytes(body[:2], "big") if len(body) >= 2 else 0
            accepted = version in (1, 2)
            if accepted:
                self.protocol_version = version
            self.send(p.frame(command, bytes([1 if accepted else 0])))
        elif command == p.GET_URCONTROL_VERSION:
            self.send(p.frame(command, b"".join(v.to_bytes(4, "big") for v in ctl.settings.controller_version)))
        elif command == p.CONTROL_PACKAGE_SETUP_OUTPUTS:
            if self.protocol_version >= 2:
                frequency = float(struct.unpack(">d", body[:8])[0]) if len(body) >= 8 else 0.0
                names = p.split_names(body[8:])
            else:
                frequency, names = 125.0, p.split_names(body)
            types = p.resolve_types(names, p.OUTPUT_TYPES)
            ok = bool(names) and all(t in p.TYPE_FORMAT for t in types) and 0 < frequency <= ctl.settings.rate
            rid = (max(self.outputs) + 1 if self.outputs else 1) if ok else 0
            if ok:
                recipe = p.Recipe(rid, names, types, frequency)
                recipe.divisor = max(1, int(round(ctl.settings.rate / frequency)))
                self.outputs[rid] = recipe
            else:
                log.warning("emulator output recipe refused", frequency=frequency,
                            unknown=[n for n, t in zip(names, types, strict=True) if t not in p.TYPE_FORMAT])
            self.send(p.frame(command, bytes([rid]) + ",".join(types).encode()))
        elif command == p.CONTROL_PACKAGE_SETUP_INPUTS:
            names = p.split_names(body)
            in_use = self.loop.inputs_owned_by_others(self, names)
            types = p.resolve_types(names, p.INPUT_TYPES, in_use)
            ok = bool(names) and all(t in p.TYPE_FORMAT for t in types) and len(self.inputs) < 255
            rid = (max(self.inputs) + 1 if self.inputs else 1) if ok else 0
            if ok:
                self.inputs[rid] = p.Recipe(rid, names, types)
                self.loop.claim_inputs(self, names)
            else:
                log.warning("emulator input recipe refused", names=names, types=types)
            self.send(p.frame(command, bytes([rid]) + ",".join(types).encode()))
        elif command == p.CONTROL_PACKAGE_START:
            self.started = bool(self.outputs) or bool(self.inputs)
            self.send(p.frame(command, bytes([1 if self.started else 0])))
        elif command == p.CONTROL_PACKAGE_PAUSE:
            self.started = False
            self.send(p.frame(command, bytes([1])))
        elif command == p.DATA_PACKAGE:
            if not body:
                return
            recipe = self.inputs.get(body[0])
            if recipe is None:
                log.warning("emulator unknown input recipe", recipe_id=body[0])
                return
            try:
                values = recipe.unpack(body[1:])
            except struct.error as exc:
                log.warning("emulator bad input package", recipe_id=body[0], size=len(body) - 1,
                            expected=recipe.struct.size, error=str(exc))
                return
            ctl.apply_inputs(values)
        elif command == p.TEXT_MESSAGE:
            pass  # a client's log message; nothing to do
        else:
            log.warning("emulator rtde unknown command", command=command)

    def on_close(self) -> None:
        self.loop.release_inputs(self)


class _DashboardConn(_Conn):
    def on_data(self, data: bytes) -> None:
        self.inbuf += data
        while b"\n" in self.inbuf:
            line, _, rest = bytes(self.inbuf).partition(b"\n")
            self.inbuf = bytearray(rest)
            reply, close = self.loop.controller.dashboard(line.decode("utf-8", errors="replace"))
            self.send((reply + "\n").encode())
            if close:
                self.flush()
                self.close()
                return


class _ScriptConn(_Conn):
    """Collects a program: ``def name():`` ... up to an ``end`` at column 0, or single lines."""

    def on_data(self, data: bytes) -> None:
        self.inbuf += data
        text = self.inbuf.decode("utf-8", errors="replace")
        while True:
            stripped = text.lstrip("\n")
            if not stripped:
                text = ""
                break
            if stripped.startswith("def ") or stripped.startswith("sec "):
                lines = stripped.split("\n")
                end_at = None
                for i, line in enumerate(lines[1:], start=1):
                    if line.rstrip() == "end":
                        end_at = i
                        break
                if end_at is None:
                    text = stripped
                    break
                program = "\n".join(lines[: end_at + 1]) + "\n"
                text = "\n".join(lines[end_at + 1 :])
                self.loop.controller.receive_script(program, self.port)
            else:
                line, sep, rest = stripped.partition("\n")
                if not sep:
                    text = stripped
                    break
                self.loop.controller.receive_script(line + "\n", self.port)
                text = rest
        self.inbuf = bytearray(text.encode())


class Loop:
    """Owns every socket of one emulated controller; ``run`` serves them until ``should_stop()``."""

    def __init__(self, controller: Controller, control_in: TextIO | None = None, control_out: TextIO | None = None):
        self.controller = controller
        self.settings: Settings = controller.settings
        self.sel = selectors.DefaultSelector()
        self.listeners: list[socket.socket] = []
        self.conns: dict[int, _Conn] = {}
        self._ids = 0
        self._owners: dict[str, int] = {}
        self.control_in = control_in
        self.control_out = control_out
        self._control_buf = ""
        self.stop_requested = False
        self._link_was_down = False
        self._silent = False
        self.ticks = 0
        self.late_ticks = 0  # ticks that started more than a period late (the host is too slow)

    def next_id(self) -> int:
        self._ids += 1
        return self._ids

    # --- sockets ---------------------------------------------------------------------------------
    def bind(self) -> None:
        """Listen on every port at ``settings.host``; for "auto", at the first loopback address
        (from a random start) where all of them are free, written back to ``settings.host``."""
        s = self.settings
        try:
            if s.host != "auto":
                self._bind_all(s.host)
                return
            for host in loopback_candidates():
                try:
                    self._bind_all(host)
                except OSError as exc:
                    if exc.errno not in (errno.EADDRINUSE, errno.EADDRNOTAVAIL):
                        raise
                    continue
                s.host = host
                return
            raise OSError(errno.EADDRINUSE, f"no loopback address 127.0.0.{AUTO_FIRST}-254 has ports {s.rtde_port}, "
                                            f"{s.dashboard_port} and {', '.join(map(str, s.script_ports))} free")
        except OSError:
            self.close()
            raise

    def _bind_all(self, host: str) -> None:
        s = self.settings
        ports = [(s.rtde_port, "rtde"), (s.dashboard_port, "dashboard")] + [(port, "script") for port in s.script_ports]
        try:
            for port, kind in ports:
                ls = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
                self.listeners.append(ls)
                ls.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                ls.bind((host, port))
                ls.listen(8)
                ls.setblocking(False)
                self.sel.register(ls, selectors.EVENT_READ, ("listen", kind, port))
        except OSError:
            for ls in self.listeners:
                try:
                    self.sel.unregister(ls)
                except (KeyError, ValueError):
                    pass
                ls.close()
            self.listeners.clear()
            raise

    def close(self) -> None:
        for conn in list(self.conns.values()):
            conn.close()
        for ls in self.listeners:
            try:
                self.sel.unregister(ls)
            except (KeyError, ValueError):
                pass
            ls.close()
        self.listeners.clear()
        if self.control_in is not None:
            try:
                self.sel.unregister(self.control_in)
            except (KeyError, ValueError):
                pass
        self.sel.close()

    def want_write(self, conn: _Conn, on: bool) -> None:
        if conn.closed or self._silent:
            return
        events = selectors.EVENT_READ | (selectors.EVENT_WRITE if on else 0)
        self.sel.modify(conn.sock, events, ("conn", conn))

    def forget(self, conn: _Conn) -> None:
        self.conns.pop(conn.id, None)
        try:
            self.sel.unregister(conn.sock)
        except (KeyError, ValueError):
            pass

    def _accept(self, ls: socket.socket, kind: str, port: int) -> None:
        try:
            sock, _ = ls.accept()
        except (BlockingIOError, OSError):
            return
        if self.controller.link_down():
            sock.close()  # the emulated link is down: nobody reaches the controller
            return
        sock.setblocking(False)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        cls = {"rtde": _RTDEConn, "dashboard": _DashboardConn, "script": _ScriptConn}[kind]
        conn = cls(self, sock, kind, port)
        self.conns[conn.id] = conn
        if not self._silent:
            self.sel.register(sock, selectors.EVENT_READ, ("conn", conn))
        if kind == "dashboard":
            conn.send(DASHBOARD_GREETING.encode())

    # --- RTDE input ownership ------------------------------------------------------------------------
    def inputs_owned_by_others(self, conn: _Conn, names: list[str]) -> set[str]:
        return {n for n in names if self._owners.get(n, conn.id) != conn.id}

    def claim_inputs(self, conn: _Conn, names: list[str]) -> None:
        for n in names:
            self._owners[n] = conn.id

    def release_inputs(self, conn: _Conn) -> None:
        for n in [n for n, owner in self._owners.items() if owner == conn.id]:
            del self._owners[n]

    # --- control channel (child process) ---------------------------------------------------------
    def _control(self) -> None:
        assert self.control_in is not None
        chunk = self.control_in.readline()
        if not chunk:
            self.stop_requested = True  # the parent went away
            return
        try:
            msg = json.loads(chunk)
        except json.JSONDecodeError:
            return
        reply: dict[str, Any] = {"id": msg.get("id"), "ok": True}
        cmd = msg.get("cmd")
        ctl = self.controller
        if cmd == "state":
            reply["result"] = ctl.state() | {"connections": self.connection_counts(), "ticks": self.ticks,
                                             "late_ticks": self.late_ticks}
        elif cmd == "fault":
            ctl.set_fault(msg["kind"], float(msg["start"]), None if msg.get("end") is None else float(msg["end"]))
        elif cmd == "clear":
            ctl.clear_faults(msg.get("kind"))
        elif cmd == "stop":
            self.stop_requested = True
        elif cmd == "ping":
            pass
        elif cmd == "analog" and ctl.analog is not None:
            if msg.get("T_base_part") is not None:
                ctl.analog.set_part(msg["T_base_part"])
            for name, value in (msg.get("override") or {}).items():
                ctl.analog.set_override(name, value)
        else:
            reply = {"id": msg.get("id"), "ok": False, "error": f"unknown command {cmd!r}"}
        assert self.control_out is not None
        self.control_out.write(json.dumps(reply) + "\n")
        self.control_out.flush()

    def connection_counts(self) -> dict[str, int]:
        counts: dict[str, int] = {"rtde": 0, "dashboard": 0, "script": 0}
        for conn in self.conns.values():
            counts[conn.kind] += 1
        return counts

    # --- the loop --------------------------------------------------------------------------------------
    def run(self, should_stop: Callable[[], bool] = lambda: False) -> None:
        if self.control_in is not None:
            self.sel.register(self.control_in, selectors.EVENT_READ, ("control",))
        period = 1.0 / self.settings.rate
        next_tick = time.monotonic()
        while not (self.stop_requested or should_stop()):
            timeout = max(0.0, next_tick - time.monotonic())
            for key, mask in self.sel.select(timeout):
                tag = key.data
                if tag[0] == "listen":
                    self._accept(key.fileobj, tag[1], tag[2])  # type: ignore[arg-type]
                elif tag[0] == "control":
                    self._control()
                else:
                    conn: _Conn = tag[1]
                    if conn.closed:
                        continue
                    if mask & selectors.EVENT_WRITE:
                        conn.flush()
                    if mask & selectors.EVENT_READ and not conn.closed:
                        try:
                            data = conn.sock.recv(65536)
                        except BlockingIOError:
                            continue
                        except OSError:
                            data = b""
                        if not data:
                            conn.close()
                        else:
                            conn.on_data(data)
            now = time.monotonic()
            if now >= next_tick:
                if now - next_tick > period:
                    self.late_ticks += 1
                self._tick()
                next_tick += period
                if now - next_tick > 10 * period:
                    next_tick = now + period  # fell far behind (debugger, suspended VM): do not burst

    def _set_silent(self, silent: bool) -> None:
        """A black-holed link (a pulled cable): sessions stay open, nothing is read or sent; what
        the clients wrote meanwhile waits in the socket buffers and arrives when the link returns."""
        log.info("emulator link silent" if silent else "emulator link audible", connections=self.connection_counts())
        self._silent = silent
        for conn in self.conns.values():
            if silent:
                try:
                    self.sel.unregister(conn.sock)
                except (KeyError, ValueError):
                    pass
            else:
                events = selectors.EVENT_READ | (selectors.EVENT_WRITE if conn.outbuf else 0)
                self.sel.register(conn.sock, events, ("conn", conn))

    def _tick(self) -> None:
        ctl = self.controller
        self.ticks += 1
        ctl.tick()
        down = ctl.link_down()
        if down and not self._link_was_down:
            log.info("emulator link down", connections=self.connection_counts())
            for conn in list(self.conns.values()):
                conn.close()
        elif self._link_was_down and not down:
            log.info("emulator link up")
        self._link_was_down = down
        silent = ctl.fault_active("robot_link_silent") is not None
        if silent != self._silent:
            self._set_silent(silent)
        if silent:
            return
        snapshot = None
        for conn in list(self.conns.values()):
            if conn.kind != "rtde" or not conn.started:  # type: ignore[attr-defined]
                continue
            for recipe in conn.outputs.values():  # type: ignore[attr-defined]
                if self.ticks % recipe.divisor == 0:
                    if snapshot is None:
                        snapshot = ctl.snapshot()
                    conn.send(recipe.pack(snapshot), droppable=True)
