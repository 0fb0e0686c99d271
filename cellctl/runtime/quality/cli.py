"""`cellctl report JOB` and `cellctl journal verify`: the part's record and the journal's chain."""

from __future__ import annotations

import argparse
from pathlib import Path

from cellctl.core.errors import CellError


def _journal_path(args: argparse.Namespace) -> Path:
    if args.journal:
        return Path(args.journal)
    from cellctl.runtime.config import load_config

    return load_config(args.config, args.overrides).journal_path()


def cmd_report(args: argparse.Namespace) -> int:
    from cellctl.runtime.journal import Journal
    from cellctl.runtime.quality.write import resolve_job, write_record

    path = _journal_path(args)
    if not path.exists():
        raise CellError(f"{path}: no journal here")
    journal = Journal(path)
    try:
        job = resolve_job(journal, args.job)
        picture = path.parent / "jobs" / job / "plan.png"
        js, html = write_record(journal, job, Path(args.out), picture if picture.is_file() else None)
    finally:
        journal.close()
    print(f"wrote {js}")
    print(f"wrote {html}")
    return 0


def cmd_verify(args: argparse.Namespace) -> int:
    from cellctl.runtime.journal import verify_journal

    path = _journal_path(args)
    verdict = verify_journal(path)
    print(f"{path}: {verdict.line()}")
    return 0 if verdict.ok else 1


def _add_journal_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--journal", default=None, help="journal file (default: the config's journal.path)")
    p.add_argument("--config", "-c", type=Path, default=None, help="cell config TOML (default: the simulated cell)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")


def register(sub) -> None:
    p = sub.add_parser("report", help="write a job's quality record: JSON and printable HTML",
                       description="Build the job's quality record from the journal and write "
                                   "OUT/<job>.record.json and OUT/<job>.record.html.")
    p.add_argument("job", metavar="JOB", help="a job id from the journal, or 'last'")
    p.add_argument("--out", "-o", default=".", help="folder for the record (default: here)")
    _add_journal_args(p)
    p.set_defaults(handler=cmd_report)


def register_journal(jsub) -> None:
    p = jsub.add_parser("verify", help="check the journal's hash chain end to end",
                        description="Exit 0 when every entry is chained as written, 1 naming the first "
                                    "broken entry otherwise.")
    _add_journal_args(p)
    p.set_defaults(handler=cmd_verify)
