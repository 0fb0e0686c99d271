"""The web HMI's view of the cells, kept from their Zenoh publications and queries (docs/hmi.md only).

One watching session subscribes to every cell's state, progress, events, plan and interlocks and
follows their liveliness; Zenoh calls those callbacks on its own threads, so they only update the
model and mark what must be read again. One worker thread does the reading (a cell's status, its
plan, its job's tile states): never a query from a Zenoh callback.

Each change goes to every browser as one JSON message: ``{"cell", "set": {key: value}}`` (the
page merges it into its copy of the cell) or ``{"cell", "event": {...}}`` (appended to its log).
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable
from typing import Any

from cellctl.planning.planview import plan_view
from cellctl.runtime import log
from cellctl.runtime.hmi.client import HmiClient
from cellctl.runtime.hmi.keys import CellKeys

_log = log.get(__name__)

Listener = Callable[[str], None]  # gets one JSON text per change
KEEP_EVENTS = 60
KEEP_FAULTS = 20
_TILE_PHASES = ("approval", "decisions", "tiles", "complete")
# the status fields docs/hmi.md documents; any other a cell sends (a current layer, inspection
# results, ...) is shown as it comes
KNOWN_STATUS = {"ok", "cell", "name", "state", "state_id", "mode", "progress", "interlocks", "laser_enable",
                "last_fault", "plan_files", "ts", "_key"}


def _dumps(obj: Any) -> str:
    return json.dumps(obj, default=str, separators=(",", ":"))


class Hub:
    def __init__(self, client: HmiClient, cells: list[str] | None = None, timeout: float = 5.0):
        self.client = client
        self.only = set(cells) if cells else None
        self.timeout = timeout
        self.cells: dict[str, dict[str, Any]] = {}
        self._lock = threading.Lock()
        self._listeners: list[Listener] = []
        self._dirty: dict[str, set[str]] = {}
        self._pending_plan: dict[str, dict] = {}
        self._state_seq: dict[str, int] = {}
        self._wake = threading.Condition(self._lock)
        self._closed = False
        self._thread = threading.Thread(target=self._work, name="webhmi-reader", daemon=True)

    # --- lifecycle --------------------------------------------------------------------------------
    def start(self) -> None:
        self._thread.start()
        self.client.watch(self._on_publication)
        self._watch_interlocks()
        for cell in self.client.cells(timeout=min(self.timeout, 3.0)):
            self._alive(cell, True)

    def _watch_interlocks(self) -> None:
        keys = [CellKeys(c).interlocks for c in sorted(self.only)] if self.only else [CellKeys("*").interlocks]
        for key in keys:
            self.client.subscribe(key, lambda msg: self._on_publication("interlocks", msg))

    def close(self) -> None:
        with self._lock:
            self._closed = True
            self._wake.notify_all()
            listeners, self._listeners = self._listeners, []
        self._thread.join(5.0)
        for fn in listeners:
            try:
                fn("")  # the stream ends
            except Exception:
                pass

    def end_streams(self) -> None:
        """Tell every browser stream to end (at shutdown, so the server need not wait for them).
        Safe from a signal handler: it takes no lock."""
        for fn in list(self._listeners):
            try:
                fn("")
            except Exception:
                pass

    # --- browsers ---------------------------------------------------------------------------------
    def subscribe(self, fn: Listener) -> dict[str, Any]:
        """Register ``fn`` and return the snapshot it starts from, with nothing lost in between."""
        with self._lock:
            self._listeners.append(fn)
            return {"cells": json.loads(_dumps(self.cells))}

    def unsubscribe(self, fn: Listener) -> None:
        with self._lock:
            if fn in self._listeners:
                self._listeners.remove(fn)

    def snapshot(self) -> dict[str, Any]:
        with self._lock:
            return {"cells": json.loads(_dumps(self.cells))}

    def _send(self, msg: dict) -> None:
        """Under the lock, so every browser gets the changes in the order the model took them."""
        text = _dumps(msg)
        for fn in list(self._listeners):
            try:
                fn(text)
            except Exception:
                _log.exception("web HMI listener failed")

    def _set(self, cell: str, **fields: Any) -> None:
        model = self._cell(cell)
        changed = {k: v for k, v in fields.items() if model.get(k) != v}
        if changed:
            model.update(changed)
            self._send({"cell": cell, "set": changed})

    def _cell(self, cell: str) -> dict[str, Any]:
        model = self.cells.get(cell)
        if model is None:
            model = self.cells[cell] = {"cell": cell, "alive": False, "name": "", "state": None, "mode": None,
                                        "progress": {}, "interlocks": None, "laser_enable": None,
                                        "last_fault": None, "faults": [], "events": [], "job": None,
                                        "job_info": None, "plan": None, "tiles": None, "in_doubt": [],
                                        "status_extra": {}}
            self._send({"cell": cell, "set": model})
        return model

    def _mark(self, cell: str, *what: str) -> None:
        self._dirty.setdefault(cell, set()).update(what)
        self._wake.notify_all()

    # --- publications (Zenoh threads) ---------------------------------------------------------------
    def _wanted(self, cell: str | None) -> bool:
        return bool(cell) and (self.only is None or cell in self.only)

    def _on_publication(self, kind: str, msg: dict) -> None:
        cell = msg.get("cell")
        if not self._wanted(cell):
            return
        try:
            with self._lock:
                if self._closed:
                    return
                getattr(self, f"_pub_{kind}")(cell, msg)
        except Exception:
            _log.exception("web HMI: publication not taken", kind=kind)

    def _alive(self, cell: str, alive: bool) -> None:
        if not self._wanted(cell):
            return
        with self._lock:
            self._pub_alive(cell, {"alive": alive})

    def _pub_alive(self, cell: str, msg: dict) -> None:
        alive = bool(msg.get("alive"))
        was = self._cell(cell).get("alive")
        self._set(cell, alive=alive)
        if was != alive:  # said by this HMI, not the cell: a killed daemon says nothing
            self._pub_events(cell, {"kind": "link", "ts": time.time(), "message": (
                "the cell is on the network" if alive else "the cell left the network (its daemon stopped, or the link is down)")})
        if alive:
            self._mark(cell, "status", "plan", "tiles")

    def _job_changed(self, cell: str, job: str | None) -> None:
        model = self._cell(cell)
        if job != model.get("job"):
            self._set(cell, job=job, job_info=None, tiles=None, in_doubt=[],
                      plan=model["plan"] if model["plan"] and model["plan"].get("job") == job else None)
            if job:
                self._mark(cell, "tiles", "plan")

    def _pub_state(self, cell: str, msg: dict) -> None:
        self._state_seq[cell] = self._state_seq.get(cell, 0) + 1
        self._set(cell, alive=True, state=msg.get("state"), state_id=msg.get("state_id"), mode=msg.get("mode"),
                  cause=msg.get("cause"), state_ts=msg.get("ts"))
        if "job" in msg:
            self._job_changed(cell, msg.get("job"))
        if msg.get("job"):
            self._mark(cell, "tiles")  # a job's status changes with the state

    def _pub_progress(self, cell: str, msg: dict) -> None:
        model = self._cell(cell)
        before = model.get("progress") or {}
        progress = {k: v for k, v in msg.items() if k != "cell"}
        self._job_changed(cell, progress.get("job"))
        self._set(cell, progress=progress, alive=True)
        job = progress.get("job")
        if not job:
            return
        if (progress.get("counts") != before.get("counts") or progress.get("phase") != before.get("phase")
                or progress.get("in_doubt") != before.get("in_doubt")):
            self._mark(cell, "tiles")
        plan = model.get("plan")
        if progress.get("phase") in _TILE_PHASES and (plan is None or plan.get("job") != job):
            self._mark(cell, "plan")
        if plan is not None and plan.get("phase") != progress.get("phase"):
            self._set(cell, plan={**plan, "phase": progress.get("phase"),
                                  "approved": plan.get("approved") or progress.get("phase") in ("tiles", "complete")})

    def _pub_events(self, cell: str, msg: dict) -> None:
        model = self._cell(cell)
        event = {k: v for k, v in msg.items() if k != "cell"}
        model["events"] = (model["events"] + [event])[-KEEP_EVENTS:]
        self._send({"cell": cell, "event": event})
        kind = event.get("kind")
        if kind == "fault":
            self._set(cell, faults=(model["faults"] + [event])[-KEEP_FAULTS:], last_fault=event.get("detail"))
        if kind in ("in_doubt", "job", "plan_refused") or (kind == "command" and event.get("command") == "decide"):
            self._mark(cell, "tiles")
        if kind == "job" and event.get("job"):
            self._job_changed(cell, event["job"])

    def _pub_plan(self, cell: str, msg: dict) -> None:
        self._pending_plan[cell] = msg  # the view is computed on the worker
        self._mark(cell, "plan_msg")

    def _pub_interlocks(self, cell: str, msg: dict) -> None:
        self._set(cell, interlocks=msg.get("interlocks"), laser_enable=msg.get("laser_enable"), alive=True)

    # --- reading (the worker thread) ------------------------------------------------------------------
    def _work(self) -> None:
        while True:
            with self._lock:
                while not self._dirty and not self._closed:
                    self._wake.wait()
                if self._closed:
                    return
                cell, what = next(iter(self._dirty.items()))
                del self._dirty[cell]
            for step in ("status", "plan_msg", "plan", "tiles"):
                if step in what:
                    try:
                        getattr(self, f"_read_{step}")(cell)
                    except Exception as exc:  # a cell that went away, a reply that timed out: later
                        _log.info("web HMI: read failed", cell=cell, what=step, error=str(exc))

    def _read_status(self, cell: str) -> None:
        with self._lock:
            seq = self._state_seq.get(cell, 0)
        replies = self.client.status(cell, timeout=self.timeout)
        if not replies or not replies[0].get("ok", True):
            return
        st = replies[0]
        with self._lock:
            fields = dict(name=st.get("name", ""), interlocks=st.get("interlocks"), laser_enable=st.get("laser_enable"),
                          last_fault=st.get("last_fault"), alive=True,
                          status_extra={k: v for k, v in st.items() if k not in KNOWN_STATUS})
            if self._state_seq.get(cell, 0) == seq:  # no state publication overtook this reply
                fields.update(state=st.get("state"), state_id=st.get("state_id"), mode=st.get("mode"))
                progress = st.get("progress") or {}
                if progress:
                    self._job_changed(cell, progress.get("job"))
                    if not self._cell(cell).get("progress"):
                        fields["progress"] = progress
            self._set(cell, **fields)
            if (st.get("progress") or {}).get("job"):
                self._mark(cell, "tiles", "plan")

    def _take_plan(self, cell: str, msg: dict) -> None:
        plan = msg.get("plan")
        if not isinstance(plan, dict):
            return
        view = plan_view(plan)
        with self._lock:
            model = self._cell(cell)
            if msg.get("job") and model.get("job") not in (None, msg.get("job")):
                return  # an older job's plan
            phase = msg.get("phase") or (model.get("progress") or {}).get("phase")
            self._set(cell, plan={"job": msg.get("job"), "approved": bool(msg.get("approved")), "phase": phase,
                                  "view": view, "files": msg.get("files") or {},
                                  "metrics": plan.get("metrics") or {}})

    def _read_plan_msg(self, cell: str) -> None:
        with self._lock:
            msg = self._pending_plan.pop(cell, None)
        if msg is not None:
            self._take_plan(cell, msg)

    def _read_plan(self, cell: str) -> None:
        with self._lock:
            model = self._cell(cell)
            job, plan = model.get("job"), model.get("plan")
        if not job or (plan is not None and plan.get("job") == job):
            return
        reply = self.client.request(CellKeys(cell).plan, timeout=self.timeout)
        if reply.get("ok"):
            self._take_plan(cell, reply)

    def _read_tiles(self, cell: str) -> None:
        with self._lock:
            job = self._cell(cell).get("job")
        if not job:
            return
        reply = self.client.request(f"{CellKeys(cell).journal_job(job)}?limit=1", timeout=self.timeout)
        if not reply.get("ok"):
            return
        states = self._tile_states(cell, job, reply)
        info = reply.get("job") or {}
        with self._lock:
            if self._cell(cell).get("job") != job:
                return
            self._set(cell, tiles={"job": job, "states": states}, in_doubt=reply.get("in_doubt") or [],
                      job_info={k: info.get(k) for k in ("id", "name", "status", "created", "updated", "spec")})

    def _tile_states(self, cell: str, job: str, reply: dict) -> list[str]:
        """Each tile's state by its place in the plan (``seq``): from the reply's ``tile_states``, or,
        from a cell that does not send them, replayed from the job's tile history entries."""
        rows = reply.get("tile_states")
        if isinstance(rows, list):
            out: list[str] = []
            for row in rows:
                seq, state = row[0], row[3]
                out += ["planned"] * (seq + 1 - len(out))
                out[seq] = state
            return out
        states: dict[int, str] = {}
        after = 0
        for _ in range(100):
            page = self.client.request(f"{CellKeys(cell).journal_job(job)}?after={after};limit=500", timeout=self.timeout)
            for e in page.get("events", []):
                d = e.get("data") or {}
                if e.get("kind") == "tile" and isinstance(d.get("seq"), int):
                    states[d["seq"]] = d.get("state", "planned")
            after = page.get("next_after")
            if not after:
                break
        n = sum((reply.get("tiles") or {}).values())
        return [states.get(i, "planned") for i in range(max(n, max(states, default=-1) + 1))]


def wait_until(pred: Callable[[], bool], timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.01)
    return pred()
