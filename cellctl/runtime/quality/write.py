"""Reading a job's rows out of the journal and writing its record (JSON and printable HTML);
the software entry the daemon journals at start, so a record names what ran the job."""

from __future__ import annotations

import hashlib
import json
import platform
from collections.abc import Callable
from functools import lru_cache
from pathlib import Path
from typing import Any

from cellctl.runtime.config import LoadedConfig
from cellctl.runtime.journal import Journal, JournalError
from cellctl.runtime.quality.html import render_html
from cellctl.runtime.quality.record import END_STATUSES, SOFTWARE_KIND, JournalRows, build_record

_PACKAGES = ("cellctl", "drivers")


def journal_rows(journal: Journal, job_id: str) -> JournalRows:
    rec = journal.job(job_id)
    job = {"id": rec.id, "cell_id": rec.cell_id, "name": rec.name, "created": rec.created, "updated": rec.updated,
           "status": rec.status, "spec": rec.spec, "plan": rec.plan}
    tiles = [{"seq": t.seq, "tile_id": t.tile_id, "pass": t.pass_, "state": t.state, "fired": t.fired,
              "updated": t.updated} for t in journal.tiles(job_id)]
    events = [{"id": e.id, "ts": e.ts, "kind": e.kind, "message": e.message, "data": e.data, "hash": e.hash}
              for e in journal.history(job_id)]
    software = [{"id": e.id, "ts": e.ts, "data": e.data} for e in journal.history(kind=SOFTWARE_KIND)]
    return JournalRows(job, tiles, events, software, journal.chain_head())


def resolve_job(journal: Journal, job: str) -> str:
    """``last`` is the latest job in the journal; anything else must be a job id there."""
    if job == "last":
        jobs = journal.jobs(limit=1)
        if not jobs:
            raise JournalError(f"{journal.path}: no job in the journal")
        return jobs[0].id
    journal.job(job)  # a JournalError naming the id and the file when there is none
    return job


def write_record(journal: Journal, job_id: str, out_dir: Path, picture: Path | None = None) -> tuple[Path, Path]:
    """``<job>.record.json`` and ``<job>.record.html`` in ``out_dir``; ``picture``: the plan PNG to
    embed beside the drawn plan, where there is one."""
    record = build_record(journal_rows(journal, job_id))
    out_dir.mkdir(parents=True, exist_ok=True)
    js = out_dir / f"{job_id}.record.json"
    html = out_dir / f"{job_id}.record.html"
    png = picture.read_bytes() if picture is not None and picture.is_file() else None
    _atomic_write(js, json.dumps(record, indent=1, default=str))
    _atomic_write(html, render_html(record, (journal.job(job_id).plan or {}), png))
    return js, html


def _atomic_write(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text, encoding="utf-8")
    tmp.replace(path)


# --- what ran the job -----------------------------------------------------------------------------

def config_hash(loaded: LoadedConfig) -> str:
    """SHA-256 of the resolved config (defaults filled in, overrides applied), keys sorted."""
    resolved = loaded.config.model_dump(mode="json")
    return hashlib.sha256(json.dumps(resolved, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def calibration_id(loaded: LoadedConfig) -> str | None:
    section = getattr(loaded.config, "calibration", None)
    cid = getattr(section, "id", None) if section is not None else None
    if cid is None:
        raw = loaded.raw.get("calibration")
        cid = raw.get("id") if isinstance(raw, dict) else None
    return str(cid) if cid is not None else None


@lru_cache(maxsize=1)
def source_hash() -> str:
    """SHA-256 over the Python sources cellctl runs from: the exact software, whatever the version says."""
    root = Path(__file__).resolve().parents[2]
    h = hashlib.sha256()
    for pkg in _PACKAGES:
        for f in sorted((root / pkg).rglob("*.py")):
            h.update(str(f.relative_to(root)).encode() + b"\0" + f.read_bytes() + b"\0")
    return h.hexdigest()


def software_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("cellctl")
    except PackageNotFoundError:
        return "unknown"


def software_entry(loaded: LoadedConfig) -> dict[str, Any]:
    return {"version": software_version(), "source_sha256": source_hash(), "config": str(loaded.path),
            "config_hash": config_hash(loaded), "calibration_id": calibration_id(loaded), "cell": loaded.config.cell.id,
            "python": platform.python_version(), "host": platform.node()}


def record_software(journal: Journal, loaded: LoadedConfig) -> None:
    """One history entry at daemon start: the records of jobs run from here on name it."""
    e = software_entry(loaded)
    journal.event(None, SOFTWARE_KIND, f"cellctl {e['version']} started, config {e['config_hash'][:12]}", e,
                  durable=True)


class RecordWriter:
    """Writes a job's record on its own thread when the job ends, so no supervisor thread waits on
    the disk: ``job_ended(job_id)`` from a listener, ``close()`` at shutdown (writes what is queued)."""

    def __init__(self, journal: Journal, job_dir: Callable[[str], Path]):
        import queue
        import threading

        self.journal = journal
        self.job_dir = job_dir
        self.written: list[tuple[Path, Path]] = []
        self._q: queue.Queue = queue.Queue()
        self._thread = threading.Thread(target=self._run, name="record-writer", daemon=True)
        self._thread.start()

    def job_ended(self, job_id: str) -> None:
        self._q.put(job_id)

    def close(self, timeout: float = 10.0) -> None:
        self._q.put(None)
        self._thread.join(timeout)

    def _run(self) -> None:
        from cellctl.runtime import log

        _log = log.get(__name__)
        while True:
            job_id = self._q.get()
            if job_id is None:
                return
            try:
                if self.journal.job(job_id).status not in END_STATUSES:
                    continue
                out = self.job_dir(job_id)
                paths = write_record(self.journal, job_id, out, out / "plan.png")
                self.written.append(paths)
                _log.info("quality record written", job=job_id, json=str(paths[0]), html=str(paths[1]))
            except Exception:  # a record that cannot be written is logged; the cell goes on
                _log.exception("quality record not written", job=job_id)
