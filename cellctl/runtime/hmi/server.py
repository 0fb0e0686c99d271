"""The HMI server: puts one supervisor on the Zenoh network under ``cellctl/<cell_id>/``.

Zenoh calls the query callbacks on its own threads and the supervisor calls its listeners on the
sequencer and interlock threads; neither may wait on the other. So a callback only queues: one
worker thread answers queries in arrival order (commands are serialised as the operator sent
them), one publisher thread sends state, progress, events and plans. A trip on the interlock
thread never waits on the network, and a flood of queries never reaches the supervisor faster
than one at a time.

Every malformed request gets a JSON reply saying what was wrong, and nothing a request carries can
stop the worker: the daemon keeps running the cell whatever arrives.
"""

from __future__ import annotations

import json
import queue
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import zenoh

from cellctl.core.errors import CellError
from cellctl.core.vocab import Refusal, State
from cellctl.runtime import log
from cellctl.runtime.hmi.keys import COMMANDS, CellKeys
from cellctl.runtime.hmi.ratelog import Throttled
from cellctl.runtime.hmi.schema import MAX_PAYLOAD, PayloadError, json_schemas, parse_command
from cellctl.runtime.journal import JournalError

_log = log.get(__name__)

JSON = zenoh.Encoding.APPLICATION_JSON
PNG = zenoh.Encoding.IMAGE_PNG
WAIT_STATES = frozenset({State.STOPPED, State.IDLE, State.HELD, State.SUSPENDED, State.COMPLETE, State.ABORTED})
_TICK = object()
STUCK_AFTER = 10.0  # seconds one request may hold the worker before the daemon counts as hung
REFUSALS_LOGGED = 10  # refused requests logged one by one per REFUSAL_INTERVAL; the rest are counted
REFUSAL_INTERVAL = 60.0  # seconds


def dumps(obj: Any) -> bytes:
    return json.dumps(obj, default=str, separators=(",", ":")).encode()


def _is_wildcard(key: str) -> bool:
    return "*" in key  # '*', '**' and the '$*' DSL


class HmiServer:
    def __init__(self, supervisor, conf: zenoh.Config, *, max_payload: int = MAX_PAYLOAD,
                 progress_rate: float = 4.0, source: str = "", max_queued: int = 256):
        from cellctl.runtime.hmi.zconfig import max_message_size

        self.sup = supervisor
        self.conf = conf
        self.keys = CellKeys(supervisor.config.cell.id)
        self.max_payload = max_payload
        self.max_message = max_message_size(conf)  # a larger query never reaches the cell: no reply
        # one warning per refused request would let a misbehaving HMI fill the disk
        self.refusals = Throttled(_log.warning, "HMI requests refused and not logged one by one",
                                  burst=REFUSALS_LOGGED, interval=REFUSAL_INTERVAL)
        self.progress_period = 1.0 / progress_rate
        self.source = source  # where the Zenoh config came from, for messages
        self.session: zenoh.Session | None = None
        self._inbox: queue.Queue = queue.Queue(maxsize=max_queued)
        self._outbox: queue.Queue = queue.Queue(maxsize=4096)
        self._threads: list[threading.Thread] = []
        self._pubs: dict[str, zenoh.Publisher] = {}
        self._decls: list[Any] = []
        self._token = None
        self._accepting = False
        self._closed = False
        self._busy_since: float | None = None
        self.dropped = 0  # publications dropped because the publisher fell behind

    @classmethod
    def from_config(cls, supervisor, loaded) -> "HmiServer":
        from cellctl.runtime.hmi.zconfig import daemon_config

        conf, source = daemon_config(loaded)
        hmi = loaded.config.hmi
        return cls(supervisor, conf, max_payload=hmi.max_payload, progress_rate=hmi.progress_rate, source=source)

    # --- lifecycle -------------------------------------------------------------------------------
    def start(self) -> None:
        try:
            self.session = zenoh.open(self.conf)
        except zenoh.ZError as exc:
            raise CellError(f"HMI: cannot open the Zenoh session ({self.source}): {str(exc).splitlines()[0]}") from None
        try:
            self._declare()
        except BaseException:
            self.close()
            raise
        self._threads = [threading.Thread(target=self._answer_loop, name="hmi-queries", daemon=True),
                         threading.Thread(target=self._publish_loop, name="hmi-publisher", daemon=True)]
        for t in self._threads:
            t.start()
        self._accepting = True
        self.sup.subscribe(self._on_supervisor)
        state = self.sup.machine.state
        self._on_supervisor("state", {"state": state.label, "state_id": int(state), "previous": None,
                                      "mode": self.sup.machine.mode.label, "cause": "HMI started"})
        _log.info("HMI up", cell=self.keys.cell, keys=f"{self.keys.root}/**", zid=str(self.session.zid()))

    def _declare(self) -> None:
        s, k = self.session, self.keys
        assert s is not None
        for name, key in (("state", k.state), ("progress", k.progress), ("events", k.events), ("plan", k.plan),
                          ("interlocks", k.interlocks)):
            self._pubs[name] = s.declare_publisher(key, encoding=JSON)
        self._pubs["plan_png"] = s.declare_publisher(k.plan_png, encoding=PNG)
        routes: list[tuple[str, Callable[[zenoh.Query], None]]] = [
            (k.cmd(c), self._command(c)) for c in COMMANDS
        ] + [(k.cmd_any, self._other_command), (k.status, self._status), (k.plan, self._plan),
             (k.plan_png, self._plan_png), (f"{k.journal}/**", self._journal), (k.schema, self._schema)]
        for key, handler in routes:
            self._decls.append(s.declare_queryable(key, lambda q, h=handler: self._enqueue(h, q)))
        self._token = s.liveliness().declare_token(k.alive)

    def stop_commands(self) -> None:
        """From now on commands are answered 'shutting down' and not run (status still answers)."""
        self._accepting = False

    def close(self) -> None:
        """Undeclare everything (the cell's liveliness token vanishes) and close the session."""
        self._accepting = False
        self._closed = True
        for q in (self._inbox, self._outbox):
            try:
                q.put(None, timeout=1.0)
            except queue.Full:
                pass
        for t in self._threads:
            t.join(timeout=5.0)
        self._threads = []
        if self.session is not None:
            try:
                if self._token is not None:
                    self._token.undeclare()
                self.session.close()
            except zenoh.ZError as exc:
                _log.warning("HMI close", error=str(exc))
            self.session = None
        self._decls, self._pubs, self._token = [], {}, None

    def health(self) -> str:
        """'' while both threads run and no request has held the worker for long."""
        dead = [t.name for t in self._threads if not t.is_alive()]
        if not self._threads or dead:
            return f"HMI thread{'s' if len(dead) != 1 else ''} {', '.join(dead) or 'not started'} not running"
        since = self._busy_since
        if since is not None and time.monotonic() - since > STUCK_AFTER:
            return f"HMI worker stuck on one request for {time.monotonic() - since:.0f} s"
        return ""

    # --- queries ---------------------------------------------------------------------------------
    def _enqueue(self, handler: Callable[[zenoh.Query], None], query: zenoh.Query) -> None:
        """On a Zenoh thread: queue, never work."""
        try:
            self._inbox.put_nowait((handler, query))
        except queue.Full:
            try:
                self._reply_err(query, "cell busy: too many requests queued, try again")
            finally:
                query.drop()

    def _answer_loop(self) -> None:
        while True:
            item = self._inbox.get()
            if item is None:
                return
            handler, query = item
            self._busy_since = time.monotonic()
            try:
                with query:
                    handler(query)
            except Exception:  # whatever a request does, the worker goes on
                _log.exception("HMI request failed", key=str(getattr(query, "key_expr", "?")))
            self._busy_since = None

    def _reply(self, query: zenoh.Query, key: str, obj: dict) -> None:
        query.reply(key, dumps({"cell": self.keys.cell, **obj}), encoding=JSON)

    def _reply_err(self, query: zenoh.Query, error: str) -> None:
        query.reply_err(dumps({"cell": self.keys.cell, "ok": False, "error": error}), encoding=JSON)

    def _command(self, name: str) -> Callable[[zenoh.Query], None]:
        key = self.keys.cmd(name)

        def answer(query: zenoh.Query) -> None:
            if str(query.key_expr) != key:
                return  # a wildcard reaches every command: _other_command answers it, none runs
            payload = query.payload
            if payload is not None and len(payload) > self.max_payload:
                reply = {"ok": False, "code": Refusal.INVALID,
                         "error": f"{name}: payload of {len(payload)} bytes is over the limit of {self.max_payload} bytes"}
                self.refusals("HMI command refused", command=name, error=reply["error"])
            elif not self._accepting:
                reply = {"ok": False, "code": Refusal.BUSY, "error": f"{name} refused: cellctl is shutting down"}
            else:
                try:
                    operator, args = parse_command(name, payload.to_bytes() if payload is not None else None,
                                                   self.max_payload)
                except PayloadError as exc:
                    self.refusals("HMI command refused", command=name, error=str(exc)[:300])
                    reply = {"ok": False, "code": Refusal.INVALID, "error": str(exc)}
                else:
                    reply = self.sup.run_command(name, args, operator)
            reply.setdefault("state", self.sup.machine.state.label)
            self._reply(query, key, {"command": name, **reply})

        return answer

    def _other_command(self, query: zenoh.Query) -> None:
        key = str(query.key_expr)
        prefix = self.keys.cmd("")
        name = key[len(prefix):] if key.startswith(prefix) else ""
        if name in COMMANDS:
            return  # its own queryable answers
        if _is_wildcard(key):
            self.refusals("HMI command refused", key=key[:200], error="wildcard command key")
            self._reply_err(query, f"{key}: commands go to one exact key, e.g. {self.keys.cmd('start')}; nothing was done")
            return
        self.refusals("HMI command refused", key=key[:200], error="unknown command")
        self._reply(query, key, {"ok": False, "code": Refusal.UNKNOWN,
                                 "error": f"unknown command {name!r}; known: {', '.join(sorted(COMMANDS))}",
                                 "state": self.sup.machine.state.label})

    def _status(self, query: zenoh.Query) -> None:
        self._reply(query, self.keys.status, {"ok": True, **self.sup.status(), "hmi": self.counts(), "ts": time.time()})

    def counts(self) -> dict[str, int]:
        """What the HMI side refused or dropped since start (for status and the logs)."""
        return {"refused": self.refusals.total, "publications_dropped": self.dropped}

    def _plan(self, query: zenoh.Query) -> None:
        job = self.sup.job
        if job is None or job.plan is None:
            self._reply(query, self.keys.plan, {"ok": False, "error": "no plan: the current job has not been planned"
                                                if job else "no plan: no job loaded", "job": job.id if job else None})
            return
        self._reply(query, self.keys.plan, {"ok": True, **self._plan_message(job)})

    def _plan_message(self, job) -> dict:
        return {"cell": self.keys.cell, "job": job.id, "approved": job.approved, "phase": job.phase,
                "plan": job.plan.to_json(), "files": job.plan_files}

    def _picture(self) -> bytes | None:
        job = self.sup.job
        path = job.plan_files.get("picture") if job else None
        try:
            return Path(path).read_bytes() if path else None
        except OSError:
            return None

    def _plan_png(self, query: zenoh.Query) -> None:
        png = self._picture()
        if png is None:
            self._reply_err(query, "no plan picture: the current job has not been planned")
        else:
            query.reply(self.keys.plan_png, png, encoding=PNG)

    def _journal(self, query: zenoh.Query) -> None:
        key = str(query.key_expr)
        job_id = key[len(self.keys.journal) + 1:] if key.startswith(self.keys.journal + "/") else ""
        params = query.parameters
        try:
            limit = _int_param(params, "limit", 50 if not job_id else 500, 1, 5000)
            after = _int_param(params, "after", 0, 0, 2**62)
        except PayloadError as exc:
            self._reply(query, self.keys.journal if not job_id or _is_wildcard(key) else key, {"ok": False, "error": str(exc)})
            return
        j = self.sup.journal
        if not job_id or _is_wildcard(key):
            jobs = [{"id": r.id, "name": r.name, "status": r.status, "created": r.created, "updated": r.updated,
                     "tiles": j.tile_counts(r.id)} for r in j.jobs(limit=limit)]
            self._reply(query, self.keys.journal, {"ok": True, "jobs": jobs})
            return
        try:
            rec = j.job(job_id)
        except JournalError as exc:
            self._reply(query, key, {"ok": False, "error": str(exc).replace(str(j.path), "the journal")})
            return
        events = []
        for ev in j.events(job_id, after=after):
            events.append({"id": ev.id, "ts": ev.ts, "kind": ev.kind, "message": ev.message, "data": ev.data})
            if len(events) >= limit:
                break
        tiles = j.tiles(job_id)
        self._reply(query, key, {
            "ok": True, "job": {"id": rec.id, "name": rec.name, "status": rec.status,
                                                        "created": rec.created, "updated": rec.updated, "spec": rec.spec},
            "tiles": j.tile_counts(job_id), "in_doubt": [t.seq for t in tiles if t.state == "in_doubt"],
            "tile_states": [[t.seq, t.tile_id, t.pass_, t.state, t.fired] for t in tiles],
            "events": events, "next_after": events[-1]["id"] if len(events) >= limit else None,
        })

    def _schema(self, query: zenoh.Query) -> None:
        self._reply(query, self.keys.schema, {"ok": True, "max_payload": self.max_payload, "max_message": self.max_message,
                                              "commands": json_schemas()})

    # --- publications ----------------------------------------------------------------------------
    def _on_supervisor(self, kind: str, data: dict) -> None:
        """On a supervisor thread: stamp and queue, never wait."""
        if self._closed:
            return
        try:
            self._outbox.put_nowait((kind, data, time.time()))
        except queue.Full:
            self.dropped += 1
            if self.dropped % 100 == 1:
                _log.warning("HMI publications dropped: the network is not keeping up", dropped=self.dropped)

    def _interlocks(self) -> dict | None:
        reading = self.sup.monitor.latest
        if reading is None:
            return None
        return {"interlocks": dict(reading.inputs), "laser_enable": reading.laser_enable}

    def _publish_loop(self) -> None:
        next_tick = time.monotonic() + self.progress_period
        last_progress: dict | None = None
        last_interlocks: dict | None = None
        while True:
            try:
                item = self._outbox.get(timeout=max(0.0, next_tick - time.monotonic()))
            except queue.Empty:
                item = _TICK
            if item is None:
                return
            self.refusals.tick()  # a flood's summary line is written when its minute is over
            try:
                if item is _TICK or item[0] == "progress":
                    # read here, not taken from the item: one thread reading the journal in turn
                    # publishes tile counts that never go backwards
                    next_tick = time.monotonic() + self.progress_period
                    progress = self.sup.progress()
                    if item is not _TICK or self.sup.machine.state not in WAIT_STATES or progress != last_progress:
                        self._put("progress", {"cell": self.keys.cell, **progress, "ts": time.time()})
                        last_progress = progress
                    inputs = self._interlocks()
                    if inputs is not None and inputs != last_interlocks:
                        self._put("interlocks", {"cell": self.keys.cell, **inputs, "ts": time.time()})
                        last_interlocks = inputs
                    continue
                kind, data, ts = item
                msg = {"cell": self.keys.cell, **data, "ts": ts}
                if kind == "state":
                    job = self.sup.job
                    self._put("state", {**msg, "job": job.id if job else None})
                elif kind == "event":
                    self._put("events", msg)
                    if data.get("kind") == "command" and data.get("command") == "mode" and data.get("ok"):
                        state = self.sup.machine.state  # a mode change is a state publication too
                        self._put("state", {"cell": self.keys.cell, "state": state.label, "state_id": int(state),
                                            "previous": state.label, "mode": self.sup.machine.mode.label,
                                            "cause": data.get("message"), "ts": ts,
                                            "job": self.sup.job.id if self.sup.job else None})
                elif kind == "plan":
                    self._put("plan", msg)
                    png = self._picture()
                    if png is not None:
                        self._pubs["plan_png"].put(png)
            except Exception:  # a failed publication must not end the publications
                _log.exception("HMI publication failed", item=str(item)[:200])

    def _put(self, name: str, obj: dict) -> None:
        self._pubs[name].put(dumps(obj))


def _int_param(params: zenoh.Parameters, name: str, default: int, lo: int, hi: int) -> int:
    raw = params.get(name)
    if raw is None or raw == "":
        return default
    try:
        value = int(raw)
    except ValueError:
        raise PayloadError(f"selector parameter {name}: must be an integer, got {raw!r}") from None
    if not lo <= value <= hi:
        raise PayloadError(f"selector parameter {name}: must be between {lo} and {hi}, got {value}")
    return value
