"""A Zenoh client of cellctl cells: what `cellctl ctl` and `cellctl status` use, and an example for
an HMI written in Python. Any Zenoh client in any language can do the same with docs/hmi.md."""

from __future__ import annotations

import json
import queue
import re
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import zenoh

from cellctl.core.errors import CellError
from cellctl.runtime.hmi.keys import ALL_CELLS, CellKeys, cell_of
from cellctl.runtime.hmi.zconfig import client_config, endpoints


class NoReply(CellError):
    """Nobody answered: the cell is not on this network, or the ACL dropped the request."""


MIN_MAX_PAYLOAD = 1024  # the smallest hmi.max_payload a cell can have: smaller commands need no size check
CONNECT_TIMEOUT = 1.0  # seconds to open the session: a loopback or LAN cell answers in milliseconds
RUN_HINT = "is `cellctl run` running?"


def zenoh_error(exc: BaseException) -> str:
    """Zenoh's error text for a person: first line, without the Rust source location it ends with."""
    text = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
    return re.sub(r"\s+at \S+\.rs:\d+\.?$", "", text).rstrip(". ")


def endpoints_of(conf: zenoh.Config) -> list[str]:
    """The endpoints a client config connects to, for messages."""
    try:
        return endpoints(conf, "connect")
    except (zenoh.ZError, ValueError):
        return []


def _decode(payload: zenoh.ZBytes) -> dict[str, Any]:
    raw = payload.to_bytes()
    try:
        obj = json.loads(raw)
    except (UnicodeDecodeError, json.JSONDecodeError):
        return {"ok": False, "error": raw.decode("utf-8", "replace")}
    return obj if isinstance(obj, dict) else {"ok": False, "error": f"unexpected reply {obj!r}"}


class HmiClient:
    def __init__(self, conf: zenoh.Config, timeout: float = 5.0, where: str = "", cell: str | None = None):
        self.timeout = timeout
        self.where = where or ", ".join(endpoints_of(conf)) or "the configured endpoints"
        try:
            self.session = zenoh.open(conf)
        except zenoh.ZError as exc:
            raise CellError(_unreachable(cell, self.where, exc, _has_credentials(conf))) from None
        self._decls: list[Any] = []
        self._limits: dict[str, dict[str, int] | None] = {}  # cell -> its schema's payload limits

    @classmethod
    def connect(cls, connect: list[str] | None = None, *, mode: str | None = None,
                zenoh_config: Path | None = None, timeout: float = 5.0,
                connect_timeout: float = CONNECT_TIMEOUT, cell: str | None = None) -> "HmiClient":
        """A session with the cell network; CellError in one line, within ``connect_timeout``, naming
        the cell and the endpoint when nothing answers there."""
        conf = client_config(connect, mode=mode, zenoh_config=zenoh_config, timeout=min(connect_timeout, timeout))
        where = ", ".join(connect) if connect else ", ".join(endpoints_of(conf)) or str(zenoh_config)
        if zenoh_config is not None:
            where += f" ({zenoh_config})"
        return cls(conf, timeout, where, cell)

    def close(self) -> None:
        for d in self._decls:
            try:
                d.undeclare()
            except zenoh.ZError:
                pass
        self._decls = []
        self.session.close()

    def __enter__(self) -> "HmiClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # --- requests --------------------------------------------------------------------------------
    def replies(self, selector: str, payload: bytes | None = None, timeout: float | None = None) -> list[dict]:
        """Every JSON reply to one query (error replies included, as dicts with ok false)."""
        out = []
        for r in self.session.get(selector, payload=payload, timeout=timeout or self.timeout):
            if r.ok is not None:
                out.append({**_decode(r.ok.payload), "_key": str(r.ok.key_expr)})
            elif r.err is not None:
                if r.err.payload.to_bytes() == b"Timeout":
                    continue  # Zenoh's own end of the wait, not an answer from anyone
                out.append(_decode(r.err.payload))
        return out

    def request(self, selector: str, payload: bytes | None = None, timeout: float | None = None) -> dict:
        """The one reply to a query addressed to one cell; NoReply when nobody answered."""
        replies = self.replies(selector, payload, timeout)
        if not replies:
            why = "no such cell on this network, or its access control does not let this principal send that"
            if payload is not None and len(payload) > MIN_MAX_PAYLOAD:
                why = (f"a payload of {len(payload)} bytes may be over what the cell's transport takes in one "
                       "message (its schema's max_message): Zenoh drops such a query unanswered; or " + why)
            raise NoReply(f"no reply from {selector} within {timeout or self.timeout:g} s: {why}")
        reply = replies[0]
        reply.pop("_key", None)
        return reply

    def command(self, cell: str, name: str, args: dict | None = None, operator: str = "cellctl",
                timeout: float | None = None) -> dict:
        """The cell's reply to one command; a payload over the cell's ``max_payload`` is refused here,
        unsent, in the cell's words (one larger than its transport takes would get no reply at all)."""
        body = json.dumps({**(args or {}), "operator": operator}).encode()
        limits = self.limits(cell, timeout) if len(body) > MIN_MAX_PAYLOAD else None
        if limits and len(body) > limits["max_payload"]:
            return {"cell": cell, "command": name, "ok": False, "sent": False,
                    "error": f"{name}: payload of {len(body)} bytes is over the limit of {limits['max_payload']} "
                             "bytes (the cell's hmi.max_payload); not sent"}
        return self.request(CellKeys(cell).cmd(name), body, timeout)

    def limits(self, cell: str, timeout: float | None = None) -> dict[str, int] | None:
        """The cell's ``max_payload`` and ``max_message`` from its schema (asked once), or None."""
        if cell not in self._limits:
            try:
                schema = self.request(CellKeys(cell).schema, timeout=timeout)
            except CellError:
                schema = {}
            self._limits[cell] = ({"max_payload": int(schema["max_payload"]),
                                   "max_message": int(schema.get("max_message") or 0)}
                                  if schema.get("ok") and "max_payload" in schema else None)
        return self._limits[cell]

    def status(self, cell: str | None = None, timeout: float | None = None) -> list[dict]:
        """The status of one cell, or of every cell that answers."""
        replies = self.replies((CellKeys(cell) if cell else ALL_CELLS).status, timeout=timeout)
        for r in replies:
            r.pop("_key", None)
        return sorted(replies, key=lambda r: str(r.get("cell")))

    def get_bytes(self, selector: str, timeout: float | None = None) -> bytes:
        for r in self.session.get(selector, timeout=timeout or self.timeout):
            if r.ok is not None:
                return r.ok.payload.to_bytes()
            if r.err is not None:
                raise CellError(_decode(r.err.payload).get("error", "error reply"))
        raise NoReply(f"no reply from {selector}")

    def cells(self, timeout: float | None = None) -> list[str]:
        """Ids of the cells whose liveliness token is on the network now."""
        for _ in range(2):  # zenoh 1.10: the first liveliness get after declaring a liveliness
            # subscriber in the same session can come back empty; the next one is right
            found = {cell_of(str(r.ok.key_expr)) for r in
                     self.session.liveliness().get(ALL_CELLS.alive, timeout=timeout or self.timeout) if r.ok is not None}
            if found:
                break
        return sorted(c for c in found if c)

    # --- watching --------------------------------------------------------------------------------
    def subscribe(self, key: str, callback: Callable[[dict], None]) -> None:
        """Call ``callback(message)`` for every JSON publication on ``key`` (e.g. ``cellctl/*/interlocks``)."""
        self._decls.append(self.session.declare_subscriber(key, lambda s: callback(_decode(s.payload))))

    def watch(self, callback: Callable[[str, dict], None], cell: str | None = None) -> None:
        """Call ``callback(kind, message)`` for every state, progress, events and plan publication of
        one cell (or every cell), and ``("alive", {"cell", "alive"})`` as cells appear and vanish.
        Callbacks run on Zenoh's threads: keep them short."""
        k = CellKeys(cell) if cell else ALL_CELLS
        for kind, key in (("state", k.state), ("progress", k.progress), ("events", k.events), ("plan", k.plan)):
            self._decls.append(self.session.declare_subscriber(key, lambda s, kind=kind: callback(kind, _decode(s.payload))))

        def alive(s: zenoh.Sample) -> None:
            callback("alive", {"cell": cell_of(str(s.key_expr)), "alive": s.kind == zenoh.SampleKind.PUT})

        self._decls.append(self.session.liveliness().declare_subscriber(k.alive, alive, history=True))


class Publications:
    """A ``watch`` callback that keeps what arrives, for a script or a test to wait on."""

    def __init__(self):
        self._q: queue.Queue = queue.Queue()
        self.seen: list[tuple[str, dict]] = []

    def __call__(self, kind: str, msg: dict) -> None:
        self._q.put((kind, msg))

    def wait(self, pred: Callable[[str, dict], bool], timeout: float = 30.0) -> dict:
        """The first publication, already seen or arriving within ``timeout``, that ``pred`` accepts.
        Publications on different keys can arrive in another order than they were sent."""
        for kind, msg in self.seen:
            if pred(kind, msg):
                return msg
        deadline = time.monotonic() + timeout
        while True:
            try:
                kind, msg = self._q.get(timeout=max(0.0, deadline - time.monotonic()))
            except queue.Empty:
                raise TimeoutError(f"no matching publication within {timeout:g} s; last: {self.seen[-4:]}") from None
            self.seen.append((kind, msg))
            if pred(kind, msg):
                return msg

    def drain(self) -> list[tuple[str, dict]]:
        """What arrived since the last wait or drain (all of it stays in ``seen``)."""
        new = []
        while True:
            try:
                new.append(self._q.get_nowait())
            except queue.Empty:
                self.seen += new
                return new


def _has_credentials(conf: zenoh.Config) -> bool:
    try:
        usrpwd = json.loads(conf.get_json("transport/auth/usrpwd")) or {}
        tls = json.loads(conf.get_json("transport/link/tls")) or {}
    except (zenoh.ZError, ValueError):
        return False
    return bool(usrpwd.get("user") or tls.get("connect_certificate"))


def _unreachable(cell: str | None, where: str, exc: BaseException, credentials: bool = False) -> str:
    who = f"cell {cell}" if cell else "the cell network"
    text = zenoh_error(exc)
    if "Unable to connect" in text:  # nothing listens there, it did not answer in time, or it refused us
        refused = " or it refused this client's certificate or password;" if credentials else ""
        return f"cannot reach {who} at {where}: nothing answered;{refused} {RUN_HINT}"
    return f"cannot reach {who} at {where}: {text}"
