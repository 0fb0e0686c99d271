"""Structured logs with structlog: readable on a terminal, one JSON object per line otherwise
(systemd's journal keeps them whole), optionally also to a file."""

from __future__ import annotations

import logging
import sys
from pathlib import Path
from typing import IO, Any

import structlog

_LEVELS = {"debug": logging.DEBUG, "info": logging.INFO, "warning": logging.WARNING, "error": logging.ERROR}
_current: dict[str, Any] = {"level": "info", "fmt": "auto", "file": None}


def current() -> dict[str, Any]:
    """How logging was last configured, for a child process to log the same way."""
    return dict(_current)


def configure(level: str = "info", fmt: str = "auto", stream: IO[str] | None = None, file: Path | None = None) -> None:
    """Logs go to ``stream`` (stderr) at ``level``; with ``file``, everything at debug too, as JSON."""
    # absolute: a child process (the planner worker) may start in another working directory
    _current.update(level=level, fmt=fmt, file=str(Path(file).resolve()) if file else None)
    stream = stream or sys.stderr
    console = fmt == "console" or (fmt == "auto" and stream.isatty())
    shared: list[Any] = [
        structlog.contextvars.merge_contextvars,
        structlog.stdlib.add_logger_name,
        structlog.processors.add_log_level,
        structlog.processors.TimeStamper(fmt="iso", utc=True),
    ]
    structlog.configure(
        processors=shared + [structlog.stdlib.ProcessorFormatter.wrap_for_formatter],
        logger_factory=structlog.stdlib.LoggerFactory(),
        wrapper_class=structlog.stdlib.BoundLogger,
        cache_logger_on_first_use=False,
    )
    renderer = structlog.dev.ConsoleRenderer(colors=stream.isatty()) if console else structlog.processors.JSONRenderer()
    root = logging.getLogger()
    for h in list(root.handlers):
        if getattr(h, "_cellctl", False):
            root.removeHandler(h)
            h.close()
    handler = logging.StreamHandler(stream)
    handler.setLevel(_LEVELS[level])
    strip_meta = structlog.stdlib.ProcessorFormatter.remove_processors_meta
    handler.setFormatter(structlog.stdlib.ProcessorFormatter(processors=[strip_meta, renderer], foreign_pre_chain=shared))
    handler._cellctl = True  # type: ignore[attr-defined]
    root.addHandler(handler)
    root_level = _LEVELS[level]
    if file is not None:
        file.parent.mkdir(parents=True, exist_ok=True)
        fh = logging.FileHandler(file)
        fh.setLevel(logging.DEBUG)
        fh.setFormatter(structlog.stdlib.ProcessorFormatter(processors=[strip_meta, structlog.processors.JSONRenderer()],
                                                            foreign_pre_chain=shared))
        fh._cellctl = True  # type: ignore[attr-defined]
        root.addHandler(fh)
        root_level = logging.DEBUG
    root.setLevel(root_level)
    for noisy in ("pymodbus", "matplotlib", "PIL", "zenoh", "transitions"):
        logging.getLogger(noisy).setLevel(max(logging.WARNING, _LEVELS[level]))


def get(name: str) -> structlog.stdlib.BoundLogger:
    return structlog.get_logger(name)
