"""The journal's hash chain: a copy of a real job's journal, tampered with one way at a time, is
found broken at the entry that was touched; an untouched one verifies; an old journal is migrated."""

from __future__ import annotations

import json
import sqlite3

from cellctl.cli import main
from cellctl.runtime import chain
from cellctl.runtime.journal import Journal, verify_journal


def _sql(path, *statements):
    db = sqlite3.connect(path)
    try:
        for st in statements:
            db.execute(*st) if isinstance(st, tuple) else db.execute(st)
        db.commit()
    finally:
        db.close()


def _ids(path, job):
    db = sqlite3.connect(path)
    try:
        return [r[0] for r in db.execute("SELECT id FROM events WHERE job_id=? ORDER BY id", (job,))]
    finally:
        db.close()


def test_an_untouched_journal_verifies_end_to_end(journal_copy):
    path, job = journal_copy
    v = verify_journal(path)
    assert v.ok, v.problem
    assert v.chained == v.entries > 20 and v.first_chained == 1
    j = Journal(path)
    try:
        assert j.chain_head() == v.head
    finally:
        j.close()


def test_one_altered_entry_is_found_and_named(journal_copy, capsys):
    path, job = journal_copy
    target = _ids(path, job)[len(_ids(path, job)) // 2]
    _sql(path, ("UPDATE events SET message = message || ' (edited)' WHERE id=?", (target,)))
    v = verify_journal(path)
    assert not v.ok and v.broken_entry == target
    assert f"entry {target} " in v.problem and "altered" in v.problem
    assert main(["journal", "verify", "--journal", str(path)]) == 1
    out = capsys.readouterr().out
    assert f"entry {target} " in out and "BROKEN" in out


def test_altered_data_with_its_hash_recomputed_still_breaks_the_next_link(journal_copy):
    path, job = journal_copy
    ids = _ids(path, job)
    target = ids[5]
    db = sqlite3.connect(path)
    row = db.execute("SELECT job_id, ts, kind, message, data, prev_hash FROM events WHERE id=?", (target,)).fetchone()
    forged = chain.entry_hash(row[5], row[0], row[1], row[2], "operator: nothing happened", row[4])
    db.execute("UPDATE events SET message=?, hash=? WHERE id=?", ("operator: nothing happened", forged, target))
    db.commit()
    db.close()
    v = verify_journal(path)
    assert not v.ok and v.broken_entry == ids[6] and f"does not follow entry {target}" in v.problem


def test_one_removed_entry_is_found_and_named(journal_copy):
    path, job = journal_copy
    ids = _ids(path, job)
    gone = ids[7]
    _sql(path, ("DELETE FROM events WHERE id=?", (gone,)))
    v = verify_journal(path)
    assert not v.ok and v.broken_entry == ids[8]
    assert f"entry {gone} removed" in v.problem


def test_the_last_entry_removed_is_found_by_the_recorded_head(journal_copy):
    path, _ = journal_copy
    db = sqlite3.connect(path)
    last = db.execute("SELECT MAX(id) FROM events").fetchone()[0]
    db.execute("DELETE FROM events WHERE id=?", (last,))
    db.commit()
    db.close()
    v = verify_journal(path)
    assert not v.ok and f"entry ids up to {last}" in v.problem and "last 1 entry was removed" in v.problem


def test_two_reordered_entries_are_found_and_named(journal_copy):
    """Swap two whole rows (content and hashes): each is still self-consistent, the links are not."""
    path, job = journal_copy
    ids = _ids(path, job)
    a, b = ids[10], ids[11]
    cols = "job_id, ts, kind, message, data, prev_hash, hash"
    db = sqlite3.connect(path)
    ra = db.execute(f"SELECT {cols} FROM events WHERE id=?", (a,)).fetchone()
    rb = db.execute(f"SELECT {cols} FROM events WHERE id=?", (b,)).fetchone()
    sets = ", ".join(f"{c.strip()}=?" for c in cols.split(","))
    db.execute(f"UPDATE events SET {sets} WHERE id=?", (*rb, a))
    db.execute(f"UPDATE events SET {sets} WHERE id=?", (*ra, b))
    db.commit()
    db.close()
    v = verify_journal(path)
    assert not v.ok and v.broken_entry == a and "reordered" in v.problem


def test_reordered_contents_without_their_hashes_are_found(journal_copy):
    path, job = journal_copy
    ids = _ids(path, job)
    a, b = ids[3], ids[4]
    cols = ["job_id", "ts", "kind", "message", "data"]
    db = sqlite3.connect(path)
    ra = db.execute(f"SELECT {', '.join(cols)} FROM events WHERE id=?", (a,)).fetchone()
    rb = db.execute(f"SELECT {', '.join(cols)} FROM events WHERE id=?", (b,)).fetchone()
    sets = ", ".join(f"{c}=?" for c in cols)
    db.execute(f"UPDATE events SET {sets} WHERE id=?", (*rb, a))
    db.execute(f"UPDATE events SET {sets} WHERE id=?", (*ra, b))
    db.commit()
    db.close()
    v = verify_journal(path)
    assert not v.ok and v.broken_entry == a


def test_a_tile_state_changed_in_the_table_is_found(journal_copy):
    path, job = journal_copy
    _sql(path, ("UPDATE tiles SET state='skipped' WHERE job_id=? AND seq=2", (job,)))
    v = verify_journal(path)
    assert not v.ok and "tile #2 is 'skipped' in the tiles table but 'done'" in v.problem


def test_a_plan_altered_in_the_jobs_table_is_found(journal_copy):
    path, job = journal_copy
    db = sqlite3.connect(path)
    plan = json.loads(db.execute("SELECT plan FROM jobs WHERE id=?", (job,)).fetchone()[0])
    plan["tiles"][0]["pose"][0] += 0.01
    db.execute("UPDATE jobs SET plan=? WHERE id=?", (json.dumps(plan), job))
    db.commit()
    db.close()
    v = verify_journal(path)
    assert not v.ok and f"job {job}: its stored plan does not match" in v.problem


def test_a_journal_from_before_the_chain_is_migrated_at_a_marked_entry(tmp_path):
    """Schema 1 (no hash columns): opened by this cellctl, the chain starts at a marked entry whose
    digest covers the old entries, and altering an old entry afterwards is found too."""
    path = tmp_path / "old.sqlite"
    db = sqlite3.connect(path)
    db.executescript("""
        CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
        CREATE TABLE jobs (id TEXT PRIMARY KEY, cell_id TEXT NOT NULL, name TEXT NOT NULL, created REAL NOT NULL,
            updated REAL NOT NULL, status TEXT NOT NULL, spec TEXT NOT NULL, plan TEXT, report TEXT);
        CREATE TABLE tiles (job_id TEXT NOT NULL REFERENCES jobs(id), seq INTEGER NOT NULL, tile_id TEXT NOT NULL,
            pass INTEGER NOT NULL, state TEXT NOT NULL, fired INTEGER NOT NULL DEFAULT 0, updated REAL NOT NULL,
            PRIMARY KEY (job_id, seq));
        CREATE TABLE events (id INTEGER PRIMARY KEY AUTOINCREMENT, job_id TEXT, ts REAL NOT NULL, kind TEXT NOT NULL,
            message TEXT NOT NULL, data TEXT);
        INSERT INTO meta VALUES ('schema', '1');
        INSERT INTO events (job_id, ts, kind, message, data) VALUES ('J1', 1.5, 'job', 'job loaded', '{"name": "a"}');
        INSERT INTO events (job_id, ts, kind, message, data) VALUES ('J1', 2.5, 'tile', 'tile #0 done', NULL);
    """)
    db.commit()
    db.close()
    v = verify_journal(path)
    assert not v.ok and "no entry carries a hash" in v.problem
    j = Journal(path)
    j.event("J1", "note", "after the migration")
    j.close()
    v = verify_journal(path)
    assert v.ok, v.problem
    # entry 3 is the schema-2 renumbering's note, before the chain: the chain's start covers it too
    assert (v.entries, v.chained, v.first_chained) == (5, 2, 4)
    _sql(path, "UPDATE events SET message='tile #0 skipped' WHERE id=2")
    v = verify_journal(path)
    assert not v.ok and "no longer match the digest" in v.problem and v.broken_entry == 1
