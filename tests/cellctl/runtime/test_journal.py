"""The job journal: tile numbers from 1, and older journals brought up to date."""

from __future__ import annotations

import sqlite3

from cellctl.runtime.journal import SCHEMA_VERSION, Journal


def test_tiles_are_numbered_from_one_in_execution_order(tmp_path):
    j = Journal(tmp_path / "j.sqlite")
    job = j.create_job("cell", "job", {})
    j.store_plan(job, {}, [("r00c00", 1), ("r00c01", 1), ("r00c00", 2)])
    assert [(t.seq, t.tile_id, t.pass_) for t in j.tiles(job)] == [(1, "r00c00", 1), (2, "r00c01", 1), (3, "r00c00", 2)]
    j.close()


def test_a_schema_1_journal_is_renumbered_from_one(tmp_path):
    path = tmp_path / "old.sqlite"
    j = Journal(path)
    job = j.create_job("cell", "job", {})
    j.store_plan(job, {}, [("a", 1), ("b", 1), ("c", 1)])
    j.tile(job, 2, "firing")
    j.close()
    db = sqlite3.connect(path)  # as schema 1 wrote it: 0, 1, 2
    db.execute("UPDATE tiles SET seq = seq - 1")
    db.execute("UPDATE meta SET value = '1' WHERE key = 'schema'")
    db.commit()
    db.close()
    j = Journal(path)
    assert [(t.seq, t.tile_id, t.state) for t in j.tiles(job)] == [(1, "a", "planned"), (2, "b", "firing"), (3, "c", "planned")]
    assert j._rows("SELECT value FROM meta WHERE key='schema'")[0][0] == str(SCHEMA_VERSION)
    assert any("renumbered" in e.message for e in j.events())
    j.close()
