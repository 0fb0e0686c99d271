"""The tile ledger of one job: every tile's state, kept in the journal and nowhere else.

The supervisor asks the ledger (that is, the journal) for a tile's state each time it needs it,
so there is no in-memory copy that could disagree with what a restart would find.
"""

from __future__ import annotations

from cellctl.core.vocab import TileState
from cellctl.runtime.journal import Journal, JournalError, TileRecord


class TileLedger:
    def __init__(self, journal: Journal, job_id: str):
        self.journal = journal
        self.job_id = job_id

    def set(self, number: int, state: TileState, message: str | None = None, durable: bool = False,
            data: dict | None = None) -> None:
        self.journal.tile(self.job_id, number, state, message, durable, data)

    def unfire(self, number: int, why: str) -> None:
        """Take back a firing record for a tile the laser was certainly never told to fire."""
        self.journal.unfire(self.job_id, number, why)

    def state(self, number: int) -> TileState | None:
        try:
            return TileState(self.journal.tile_state(self.job_id, number))
        except (JournalError, ValueError):
            return None

    def tiles(self) -> list[TileRecord]:
        return self.journal.tiles(self.job_id)

    def get(self, number: int) -> TileRecord | None:
        return next((t for t in self.tiles() if t.seq == number), None)

    def in_doubt(self) -> list[int]:
        return [t.seq for t in self.tiles() if t.state == TileState.IN_DOUBT]

    def counts(self) -> dict[str, int]:
        return self.journal.tile_counts(self.job_id)
