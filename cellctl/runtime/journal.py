"""The durable job journal: SQLite in WAL mode, so a killed daemon loses nothing it recorded.

A tile is written as ``firing`` and committed with a full sync *before* the laser is armed, and as
``done`` after the laser reports it complete. A tile found in ``firing`` when a job is reopened was
therefore maybe fired, maybe not: it becomes ``in_doubt`` until an operator decides.

Every commit in WAL mode survives the daemon being killed (the WAL is in the OS's page cache once
COMMIT returns); only a power loss can take back a commit that was not synced. ``firing`` records,
job status changes, faults and operator commands are synced (``synchronous=FULL``); ``done`` is not:
a power loss can at worst turn the last done tile back into firing, that is in doubt, the safe side,
and the next synced commit (the next tile's ``firing``) syncs it along with everything before it.

Every history entry (the events table) carries the SHA-256 of the entry before it and its own
(cellctl/chain.py), written in the same transaction as the entry, so the durable and the WAL paths
chain alike; SQLite's own ``sqlite_sequence`` keeps the highest entry id ever given, so entries cut
off the end show too. A journal written before the
chain (schema 1) is migrated when opened: the chain starts at a marked entry that holds a digest of
every entry before it. `cellctl journal verify` checks the chain end to end.
"""

from __future__ import annotations

import hashlib
import json
import secrets
import sqlite3
import threading
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

from cellctl.core.errors import CellError
from cellctl.runtime import chain

# 2: tiles are numbered from 1 (the number plan.png shows; 1 counted from 0)
# 3: the events table is hash-chained (prev_hash, hash)
SCHEMA_VERSION = 3

TILE_STATES = ("planned", "moving", "settled", "firing", "done", "in_doubt", "skipped")
ACTIVE_JOB_STATUSES = ("loaded", "scanning", "planning", "awaiting_approval", "running", "held", "suspended")
JOB_STATUSES = ACTIVE_JOB_STATUSES + ("complete", "stopped", "aborted", "rejected")

_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS jobs (
    id TEXT PRIMARY KEY,
    cell_id TEXT NOT NULL,
    name TEXT NOT NULL,
    created REAL NOT NULL,
    updated REAL NOT NULL,
    status TEXT NOT NULL,
    spec TEXT NOT NULL,
    plan TEXT,
    report TEXT
);
CREATE TABLE IF NOT EXISTS tiles (
    job_id TEXT NOT NULL REFERENCES jobs(id),
    seq INTEGER NOT NULL,
    tile_id TEXT NOT NULL,
    pass INTEGER NOT NULL,
    state TEXT NOT NULL,
    fired INTEGER NOT NULL DEFAULT 0,
    updated REAL NOT NULL,
    PRIMARY KEY (job_id, seq)
);
CREATE TABLE IF NOT EXISTS events (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    job_id TEXT,
    ts REAL NOT NULL,
    kind TEXT NOT NULL,
    message TEXT NOT NULL,
    data TEXT,
    prev_hash TEXT,
    hash TEXT
);
CREATE INDEX IF NOT EXISTS events_job ON events(job_id, id);
"""


class JournalError(CellError):
    pass


@dataclass(frozen=True)
class JobRecord:
    id: str
    cell_id: str
    name: str
    created: float
    updated: float
    status: str
    spec: dict[str, Any]
    plan: dict[str, Any] | None


@dataclass(frozen=True)
class TileRecord:
    seq: int
    tile_id: str
    pass_: int
    state: str
    fired: int
    updated: float


@dataclass(frozen=True)
class EventRecord:
    id: int
    job_id: str | None
    ts: float
    kind: str
    message: str
    data: dict[str, Any] | None


def new_job_id() -> str:
    return time.strftime("J%Y%m%d-%H%M%S", time.gmtime()) + "-" + secrets.token_hex(2)


class Journal:
    """One SQLite file, one connection shared by the daemon's threads under a lock."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._db = sqlite3.connect(str(self.path), isolation_level=None, check_same_thread=False, timeout=10)
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.execute("PRAGMA synchronous=NORMAL")
            self._db.execute("PRAGMA foreign_keys=ON")
            self._db.executescript(_SCHEMA)
            row = self._db.execute("SELECT value FROM meta WHERE key='schema'").fetchone()
        except sqlite3.DatabaseError as exc:
            raise JournalError(f"{self.path}: cannot open the journal: {exc}") from None
        self._lock = threading.Lock()
        if row is None:
            self._db.execute("INSERT INTO meta VALUES ('schema', ?)", (str(SCHEMA_VERSION),))
        elif int(row[0]) == 1:
            self._renumber_from_one()
            self._migrate_to_chain()
        elif int(row[0]) == 2:
            self._migrate_to_chain()
        elif int(row[0]) != SCHEMA_VERSION:
            raise JournalError(f"{self.path}: journal schema {row[0]}, this cellctl reads {SCHEMA_VERSION}")

    def _migrate_to_chain(self) -> None:
        """Schema 1 had no chain: add the columns and start the chain at a marked entry whose data
        holds a digest of every entry before it, so those are covered from here on as well."""
        with self._lock:
            self._db.execute("PRAGMA synchronous=FULL")
            try:
                self._db.execute("BEGIN IMMEDIATE")
                cols = {r[1] for r in self._db.execute("PRAGMA table_info(events)")}
                for col in ("prev_hash", "hash"):
                    if col not in cols:
                        self._db.execute(f"ALTER TABLE events ADD COLUMN {col} TEXT")
                old = [chain.Entry(*r) for r in self._db.execute(
                    "SELECT id, job_id, ts, kind, message, data FROM events ORDER BY id")]
                data = json.dumps({"earlier": len(old), "earlier_digest": chain.legacy_digest(old),
                                   "from_schema": 2})
                self._insert_event(_Ev(None, time.time(), chain.CHAIN_KIND,
                                       f"hash chain starts here; {len(old)} earlier entries covered by their digest",
                                       data), (0, chain.GENESIS))
                self._db.execute("UPDATE meta SET value=? WHERE key='schema'", (str(SCHEMA_VERSION),))
                self._db.execute("COMMIT")
            except BaseException:
                if self._db.in_transaction:
                    self._db.execute("ROLLBACK")
                raise
            finally:
                self._db.execute("PRAGMA synchronous=NORMAL")

    def _renumber_from_one(self) -> None:
        """A schema-1 journal counted tiles from 0: shift them to the numbers plan.png shows (through
        negative numbers, so no two rows ever share a key)."""
        self._db.executescript(
            "BEGIN IMMEDIATE;"
            "UPDATE tiles SET seq = -(seq + 1);"
            "UPDATE tiles SET seq = -seq;"
            "UPDATE meta SET value = '2' WHERE key = 'schema';"
            "INSERT INTO events (job_id, ts, kind, message) VALUES "
            f"(NULL, {time.time()!r}, 'note', 'journal schema 1 -> 2: tiles renumbered from 1; tile numbers "
            "in earlier history lines count from 0');"
            "COMMIT;")

    def close(self) -> None:
        with self._lock:
            try:
                self._db.execute("PRAGMA wal_checkpoint(TRUNCATE)")
            except sqlite3.Error:
                pass
            self._db.close()

    # --- writing ---------------------------------------------------------------------------------
    def _head(self) -> tuple[int, str]:
        """(id, hash) of the last entry, inside the writing transaction (so no other writer is between)."""
        row = self._db.execute("SELECT id, hash FROM events ORDER BY id DESC LIMIT 1").fetchone()
        if row is None:
            return 0, chain.GENESIS
        if row[1] is None:
            raise JournalError(f"{self.path}: entry {row[0]} carries no hash: the chain is broken "
                               "(run `cellctl journal verify`)")
        return row[0], row[1]

    def _insert_event(self, ev: "_Ev", head: tuple[int, str]) -> tuple[int, str]:
        h = chain.entry_hash(head[1], ev.job_id, ev.ts, ev.kind, ev.message, ev.data)
        cur = self._db.execute(
            "INSERT INTO events (job_id, ts, kind, message, data, prev_hash, hash) VALUES (?,?,?,?,?,?,?)",
            (ev.job_id, float(ev.ts), ev.kind, ev.message, ev.data, head[1], h))
        return int(cur.lastrowid), h

    def chain_head(self) -> tuple[int, str] | None:
        """(id, hash) of the journal's last entry: what a quality record quotes."""
        rows = self._rows("SELECT id, hash FROM events ORDER BY id DESC LIMIT 1")
        return (rows[0][0], rows[0][1]) if rows else None

    def _write(self, statements: Iterable["tuple[str, tuple] | _Ev"], durable: bool = False) -> None:
        with self._lock:
            if durable:
                self._db.execute("PRAGMA synchronous=FULL")
            try:
                self._db.execute("BEGIN IMMEDIATE")
                head = None
                for st in statements:
                    if isinstance(st, _Ev):
                        head = self._insert_event(st, head or self._head())
                    else:
                        self._db.execute(*st)
                self._db.execute("COMMIT")
            except BaseException:
                if self._db.in_transaction:
                    self._db.execute("ROLLBACK")
                raise
            finally:
                if durable:
                    self._db.execute("PRAGMA synchronous=NORMAL")

    def create_job(self, cell_id: str, name: str, spec: dict[str, Any]) -> str:
        job_id = new_job_id()
        now = time.time()
        self._write(
            [
                (
                    "INSERT INTO jobs (id, cell_id, name, created, updated, status, spec) VALUES (?,?,?,?,?,?,?)",
                    (job_id, cell_id, name, now, now, "loaded", json.dumps(spec)),
                ),
                _event_sql(job_id, now, "job", f"job {name!r} loaded", spec),
            ],
            durable=True,
        )
        return job_id

    def set_status(self, job_id: str, status: str, message: str | None = None) -> None:
        if status not in JOB_STATUSES:
            raise JournalError(f"unknown job status {status!r}")
        now = time.time()
        self._write(
            [
                ("UPDATE jobs SET status=?, updated=? WHERE id=?", (status, now, job_id)),
                _event_sql(job_id, now, "job", message or f"job {status}", {"status": status}),
            ],
            durable=True,
        )

    def store_plan(self, job_id: str, plan: dict[str, Any], tiles: list[tuple[str, int]], first: int = 1) -> None:
        """Keep the plan and one 'planned' row per (tile id, pass), in execution order, numbered from
        ``first``: the tile number (``seq``) the plan picture, status, events and `decide` all use.
        A job's first plan is numbered from 1; a later pass's plan (a rework) from after the tiles
        the job already has, which stay as they are. The history entry carries the stored plan's
        SHA-256, so the chain covers the plan too."""
        now = time.time()
        plan_text = json.dumps(plan)
        statements: list[Any] = [
            ("UPDATE jobs SET plan=?, updated=? WHERE id=?", (plan_text, now, job_id)),
            ("DELETE FROM tiles WHERE job_id=? AND seq>=?", (job_id, first)),
        ]
        statements += [
            ("INSERT INTO tiles (job_id, seq, tile_id, pass, state, updated) VALUES (?,?,?,?,?,?)",
             (job_id, seq, tile_id, pass_, "planned", now))
            for seq, (tile_id, pass_) in enumerate(tiles, start=first)
        ]
        what = f"plan stored: {len(tiles)} tiles" + (f" (#{first}..#{first + len(tiles) - 1})" if first > 1 else "")
        statements.append(_event_sql(job_id, now, "plan", what,
                                     {"plan_sha256": hashlib.sha256(plan_text.encode()).hexdigest(), "first": first}))
        self._write(statements, durable=True)

    def update_plan(self, job_id: str, plan: dict[str, Any], message: str, data: dict[str, Any] | None = None) -> None:
        """Replace the job's plan with one of the same tiles (moved with a re-clamped part, say),
        keeping every tile's state and history; the entry carries the new plan's SHA-256."""
        now = time.time()
        plan_text = json.dumps(plan)
        self._write([("UPDATE jobs SET plan=?, updated=? WHERE id=?", (plan_text, now, job_id)),
                     _event_sql(job_id, now, "plan", message,
                                {**(data or {}), "plan_sha256": hashlib.sha256(plan_text.encode()).hexdigest()})],
                    durable=True)

    def store_report(self, job_id: str, report: dict[str, Any]) -> None:
        self._write([("UPDATE jobs SET report=?, updated=? WHERE id=?", (json.dumps(report), time.time(), job_id))])

    def tile(self, job_id: str, seq: int, state: str, message: str | None = None, durable: bool = False,
             data: dict[str, Any] | None = None) -> None:
        """Record a tile's new state; ``firing`` is always written with a full sync (see the module text
        for why ``done`` need not be). ``data``: what was measured for the tile (``recipe_id``,
        ``standoff_m``, read-backs, ...), kept in its history entry, where the quality record finds it."""
        if state not in TILE_STATES:
            raise JournalError(f"unknown tile state {state!r}")
        now = time.time()
        fired = ", fired=fired+1" if state == "firing" else ""
        statements = [(f"UPDATE tiles SET state=?, updated=?{fired} WHERE job_id=? AND seq=?", (state, now, job_id, seq))]
        if message is not None or data or state in ("firing", "done", "in_doubt", "skipped"):
            statements.append(_event_sql(job_id, now, "tile", message or f"tile #{seq} {state}",
                                         {**(data or {}), "seq": seq, "state": state}))
        self._write(statements, durable=durable or state == "firing")

    def unfire(self, job_id: str, seq: int, why: str) -> None:
        """Take back a ``firing`` record for a tile the laser was certainly never told to fire (the last
        check before emission refused): back to planned, the fired count as it was."""
        now = time.time()
        self._write([
            ("UPDATE tiles SET state='planned', updated=?, fired=MAX(fired-1, 0) WHERE job_id=? AND seq=? "
             "AND state='firing'", (now, job_id, seq)),
            _event_sql(job_id, now, "tile", f"tile #{seq} not fired: {why}", {"seq": seq, "state": "planned"}),
        ], durable=True)

    def event(self, job_id: str | None, kind: str, message: str, data: dict[str, Any] | None = None,
              durable: bool = False, ts: float | None = None) -> None:
        """One history line; ``ts`` (time.time()) when it happened earlier than it is written."""
        self._write([_event_sql(job_id, time.time() if ts is None else ts, kind, message, data)], durable=durable)

    def recover(self, job_id: str) -> list[int]:
        """After a restart: firing -> in_doubt, moving/settled -> planned. Returns in-doubt seqs."""
        with self._lock:
            rows = self._db.execute(
                "SELECT seq FROM tiles WHERE job_id=? AND state='firing' ORDER BY seq", (job_id,)
            ).fetchall()
        doubt = [r[0] for r in rows]
        now = time.time()
        statements: list[Any] = [
            ("UPDATE tiles SET state='in_doubt', updated=? WHERE job_id=? AND state='firing'", (now, job_id)),
            ("UPDATE tiles SET state='planned', updated=? WHERE job_id=? AND state IN ('moving','settled')",
             (now, job_id)),
        ]
        statements += [
            _event_sql(job_id, now, "tile", f"tile #{s} in doubt: it was firing when cellctl stopped",
                       {"seq": s, "state": "in_doubt"})
            for s in doubt
        ]
        self._write(statements, durable=True)
        return doubt

    # --- reading ---------------------------------------------------------------------------------
    def _rows(self, sql: str, args: tuple = ()) -> list[tuple]:
        with self._lock:
            return self._db.execute(sql, args).fetchall()

    def job(self, job_id: str) -> JobRecord:
        rows = self._rows("SELECT id, cell_id, name, created, updated, status, spec, plan FROM jobs WHERE id=?", (job_id,))
        if not rows:
            raise JournalError(f"no job {job_id!r} in {self.path}")
        r = rows[0]
        return JobRecord(r[0], r[1], r[2], r[3], r[4], r[5], json.loads(r[6]), json.loads(r[7]) if r[7] else None)

    def jobs(self, statuses: Iterable[str] | None = None, limit: int = 50) -> list[JobRecord]:
        sql = "SELECT id FROM jobs"
        args: tuple = ()
        if statuses is not None:
            st = tuple(statuses)
            sql += f" WHERE status IN ({','.join('?' * len(st))})"
            args = st
        sql += " ORDER BY created DESC, rowid DESC LIMIT ?"
        return [self.job(r[0]) for r in self._rows(sql, args + (limit,))]

    def unfinished_jobs(self) -> list[JobRecord]:
        return self.jobs(ACTIVE_JOB_STATUSES)

    def tiles(self, job_id: str) -> list[TileRecord]:
        rows = self._rows(
            "SELECT seq, tile_id, pass, state, fired, updated FROM tiles WHERE job_id=? ORDER BY seq", (job_id,)
        )
        return [TileRecord(*r) for r in rows]

    def tile_state(self, job_id: str, seq: int) -> str:
        rows = self._rows("SELECT state FROM tiles WHERE job_id=? AND seq=?", (job_id, seq))
        if not rows:
            raise JournalError(f"job {job_id} has no tile #{seq}")
        return rows[0][0]

    def history(self, job_id: str | None = None, kind: str | None = None) -> list[chain.Entry]:
        """History entries as stored, with their hashes: one job's (``job_id``), or every job's and
        none's of one ``kind``."""
        sql = "SELECT id, job_id, ts, kind, message, data, prev_hash, hash FROM events"
        where, args = [], []
        if job_id is not None:
            where.append("job_id=?")
            args.append(job_id)
        if kind is not None:
            where.append("kind=?")
            args.append(kind)
        if where:
            sql += " WHERE " + " AND ".join(where)
        return [chain.Entry(*r) for r in self._rows(sql + " ORDER BY id", tuple(args))]

    def tile_counts(self, job_id: str) -> dict[str, int]:
        rows = self._rows("SELECT state, COUNT(*) FROM tiles WHERE job_id=? GROUP BY state", (job_id,))
        return {state: n for state, n in rows}

    def events(self, job_id: str | None = None, after: int = 0) -> Iterator[EventRecord]:
        if job_id is None:
            rows = self._rows("SELECT id, job_id, ts, kind, message, data FROM events WHERE id>? ORDER BY id", (after,))
        else:
            rows = self._rows(
                "SELECT id, job_id, ts, kind, message, data FROM events WHERE job_id=? AND id>? ORDER BY id",
                (job_id, after),
            )
        for r in rows:
            yield EventRecord(r[0], r[1], r[2], r[3], r[4], json.loads(r[5]) if r[5] else None)


class _Ev(NamedTuple):
    """One history entry to insert; _write chains it to the one before."""

    job_id: str | None
    ts: float
    kind: str
    message: str
    data: str | None


def _event_sql(job_id: str | None, ts: float, kind: str, message: str, data: dict[str, Any] | None) -> _Ev:
    return _Ev(job_id, float(ts), kind, message, json.dumps(data, default=str) if data is not None else None)


# --- verifying -------------------------------------------------------------------------------------

def verify_journal(path: str | Path) -> chain.Verdict:
    """Check a journal file end to end without writing to it: the hash chain over every history
    entry, the highest entry id SQLite handed out, each job's stored plan against the hash its history recorded, and
    each tile's state in the tiles table against its last state in the history."""
    path = Path(path)
    if not path.is_file():
        raise JournalError(f"{path}: no journal here")
    try:
        db = sqlite3.connect(f"file:{path}?mode=ro", uri=True, timeout=10)
    except sqlite3.Error as exc:
        raise JournalError(f"{path}: cannot open the journal: {exc}") from None
    try:
        cols = {r[1] for r in db.execute("PRAGMA table_info(events)")}
        if not cols:
            raise JournalError(f"{path}: not a cellctl journal (no events table)")
        hashed = "hash" in cols
        rows = db.execute(f"SELECT id, job_id, ts, kind, message, data{', prev_hash, hash' if hashed else ''} "
                          "FROM events ORDER BY id").fetchall()
        entries = [chain.Entry(*r) for r in rows]
        # AUTOINCREMENT never hands out an id twice, and sqlite_sequence keeps the highest it gave:
        # entries cut off the end leave it above the last id
        seq_row = db.execute("SELECT seq FROM sqlite_sequence WHERE name='events'").fetchone()
        verdict = chain.verify(entries, int(seq_row[0]) if seq_row else None)
        if not verdict.ok:
            return verdict
        problem = _check_tables(db, entries)
        if problem:
            return chain.Verdict(False, verdict.entries, verdict.chained, verdict.first_chained, verdict.head,
                                 problem[1], problem[0])
        return verdict
    except sqlite3.DatabaseError as exc:
        raise JournalError(f"{path}: cannot read the journal: {exc}") from None
    finally:
        db.close()


_QUIET_TILE_STATES = ("planned", "moving", "settled")  # states the history records only sometimes


def _check_tables(db: sqlite3.Connection, entries: list[chain.Entry]) -> tuple[int | None, str] | None:
    """(entry id, why) where the mutable tables disagree with the chained history, or None."""
    plan_hash: dict[str, tuple[int, str]] = {}
    last_tile: dict[tuple[str, int], tuple[int, str]] = {}
    for e in entries:
        if not e.job_id or not e.data:
            continue
        try:
            data = json.loads(e.data)
        except json.JSONDecodeError:
            continue
        if not isinstance(data, dict):
            continue
        if e.kind == "plan" and "plan_sha256" in data:
            plan_hash[e.job_id] = (e.id, data["plan_sha256"])
            for key in [k for k in last_tile if k[0] == e.job_id]:
                del last_tile[key]  # a new plan replaces the tile rows
        elif e.kind == "tile" and isinstance(data.get("seq"), int) and isinstance(data.get("state"), str):
            last_tile[(e.job_id, data["seq"])] = (e.id, data["state"])
    for job_id, plan in db.execute("SELECT id, plan FROM jobs WHERE plan IS NOT NULL"):
        rec = plan_hash.get(job_id)
        if rec is not None and hashlib.sha256(plan.encode()).hexdigest() != rec[1]:
            return rec[0], f"job {job_id}: its stored plan does not match the hash entry {rec[0]} recorded (altered)"
    for job_id, seq, state in db.execute("SELECT job_id, seq, state FROM tiles ORDER BY job_id, seq"):
        rec = last_tile.get((job_id, seq))
        if rec is None:
            continue
        expected = rec[1]
        ok = state == expected or (expected == "planned" and state in _QUIET_TILE_STATES)
        if not ok:
            return rec[0], (f"job {job_id} tile #{seq} is {state!r} in the tiles table but {expected!r} in the "
                            f"history (entry {rec[0]}): the table was altered")
    return None
