"""The journal's hash chain: each history entry carries the hash of the one before it, so an entry
altered, removed or moved after it was written shows, and a quality record that quotes the chain's
head pins the whole history up to it.

An entry's hash is SHA-256 over the UTF-8 bytes of one JSON array,
``[prev_hash, job_id, ts, kind, message, data]``, written with no spaces (``","`` and ``":"``),
non-ASCII characters as they are, ``ts`` as the shortest decimal that reads back as the same
double (Python's ``repr``), ``job_id`` and ``data`` as stored (``data`` is the JSON text the journal
keeps, not re-encoded; ``null`` where there is none). The first entry's ``prev_hash`` is 64 zeros.
A journal written before the chain existed starts it at a marked entry (kind ``chain``) whose data
holds the count and a digest of every entry before it.

Everything here is pure: rows in, a verdict out. cellctl/journal.py writes the chain.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

GENESIS = "0" * 64
CHAIN_KIND = "chain"


@dataclass(frozen=True)
class Entry:
    """One row of the journal's events table as stored."""

    id: int
    job_id: str | None
    ts: float
    kind: str
    message: str
    data: str | None  # the stored JSON text
    prev_hash: str | None = None
    hash: str | None = None


def canonical(prev_hash: str, job_id: str | None, ts: float, kind: str, message: str, data: str | None) -> bytes:
    return json.dumps([prev_hash, job_id, float(ts), kind, message, data], separators=(",", ":"),
                      ensure_ascii=False, allow_nan=False).encode("utf-8")


def entry_hash(prev_hash: str, job_id: str | None, ts: float, kind: str, message: str, data: str | None) -> str:
    return hashlib.sha256(canonical(prev_hash, job_id, ts, kind, message, data)).hexdigest()


def legacy_digest(entries: Iterable[Entry]) -> str:
    """A digest of entries written before the chain started (each with its id), for the chain-start mark."""
    h = hashlib.sha256()
    for e in entries:
        h.update(json.dumps([e.id, e.job_id, float(e.ts), e.kind, e.message, e.data], separators=(",", ":"),
                            ensure_ascii=False).encode("utf-8"))
        h.update(b"\n")
    return h.hexdigest()


@dataclass(frozen=True)
class Verdict:
    ok: bool
    entries: int  # rows in the history
    chained: int  # rows covered by the chain
    first_chained: int | None  # id of the first entry the chain covers
    head: tuple[int, str] | None  # (id, hash) of the last entry
    problem: str = ""  # what is wrong, naming the first broken entry
    broken_entry: int | None = None

    def line(self) -> str:
        if not self.ok:
            return f"BROKEN: {self.problem}"
        if not self.entries:
            return "OK: the journal has no entries"
        start = f" from entry {self.first_chained}" if self.first_chained is not None else ""
        legacy = self.entries - self.chained
        older = f" ({legacy} older entries before the chain covered by its start digest)" if legacy else ""
        head = f"; head entry {self.head[0]} {self.head[1]}" if self.head else ""
        return f"OK: {self.chained} entries chained{start}{older}{head}"


def _describe(e: Entry) -> str:
    msg = e.message if len(e.message) <= 60 else e.message[:57] + "..."
    job = f", job {e.job_id}" if e.job_id else ""
    return f"entry {e.id} ({e.kind}{job}: {msg!r})"


def verify(entries: Sequence[Entry], last_id: int | None = None) -> Verdict:
    """Check the chain end to end; the verdict names the first entry where it breaks.

    ``entries`` in id order; ``last_id`` the highest entry id the journal ever handed out (SQLite's
    AUTOINCREMENT sequence), so a history whose last entries were cut off is found too."""
    n = len(entries)

    def broken(e: Entry | None, why: str, chained: int, first: int | None) -> Verdict:
        return Verdict(False, n, chained, first, None, why, e.id if e is not None else None)

    i = 0
    while i < n and entries[i].hash is None:
        i += 1
    legacy = list(entries[:i])
    if i == n:  # nothing chained
        if legacy:
            return broken(legacy[0], f"no entry carries a hash: {n} entries written without the chain "
                                     "(a journal older than the chain that no cellctl with the chain has opened)", 0, None)
        if last_id:
            return broken(None, f"the journal has no entries but handed out entry ids up to {last_id}: "
                                "every entry was removed", 0, None)
        return Verdict(True, 0, 0, None, None)
    first = entries[i]
    if legacy:
        if first.kind != CHAIN_KIND:
            return broken(first, f"{_describe(first)} is the first with a hash but does not mark the chain's start, "
                                 f"and {len(legacy)} entries before it have none (entry {legacy[-1].id} or an "
                                 "earlier one was stripped of its hash)", 0, first.id)
        try:
            mark = json.loads(first.data or "{}")
        except json.JSONDecodeError:
            mark = {}
        if mark.get("earlier") != len(legacy) or mark.get("earlier_digest") != legacy_digest(legacy):
            # find which old entry, if the count still matches, by its position
            return broken(legacy[0] if mark.get("earlier") == len(legacy) else first,
                          f"the {len(legacy)} entries before the chain's start (entries {legacy[0].id} to "
                          f"{legacy[-1].id}) no longer match the digest {_describe(first)} recorded "
                          f"({mark.get('earlier')} entries): one of them was altered, removed or moved", 0, first.id)
    prev: Entry | None = None
    chained = 0
    for e in entries[i:]:
        if e.hash is None:
            return broken(e, f"{_describe(e)} carries no hash (written around the chain, or stripped)", chained, first.id)
        if entry_hash(e.prev_hash or "", e.job_id, e.ts, e.kind, e.message, e.data) != e.hash:
            return broken(e, f"{_describe(e)} does not match its hash: it was altered after it was written",
                          chained, first.id)
        expected = prev.hash if prev is not None else GENESIS
        if e.prev_hash != expected:
            if prev is None:
                why = (f"{_describe(e)} is the first entry but names a predecessor: the entries before it "
                       "were removed")
            elif e.id != prev.id + 1 and e.id > prev.id:
                gap = f"entry {prev.id + 1}" if e.id == prev.id + 2 else f"entries {prev.id + 1} to {e.id - 1}"
                why = f"{_describe(e)} does not follow entry {prev.id}: {gap} removed"
            else:
                why = (f"{_describe(e)} does not follow entry {prev.id}: entries were moved (reordered) "
                       "or one between them removed")
            return broken(e, why, chained, first.id)
        prev = e
        chained += 1
    assert prev is not None
    head = (prev.id, prev.hash or "")
    if last_id is not None and last_id > prev.id:
        k = last_id - prev.id
        why = (f"the history ends at entry {prev.id} but the journal handed out entry ids up to {last_id}: "
               f"the last {k} entr{'y was' if k == 1 else 'ies were'} removed")
        return Verdict(False, n, chained, first.id, head, why, None)
    return Verdict(True, n, chained, first.id, head)
