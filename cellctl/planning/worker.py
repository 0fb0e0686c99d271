"""Perception and planning in a child process, so that seconds of number crunching never starve
the interlock monitor, the drivers' I/O threads or the HMI of the daemon's interpreter lock.

One long-lived worker (spawned, warmed up in the background) takes one request at a time over a
pipe. A job that must stop while planning (Abort, Stop, shutdown) kills the worker; the next
request starts a fresh one.
"""

from __future__ import annotations

import multiprocessing as mp
import threading
import time
import traceback
from dataclasses import dataclass
from typing import Any, Callable

from cellctl import log
from drivers.base import CellError

_log = log.get(__name__)


@dataclass(frozen=True)
class PlanRequest:
    captures: list  # drivers.base.Capture
    config: Any  # CellConfig
    prompts: list
    out_dir: str
    title: str


@dataclass(frozen=True)
class PlanResult:
    plan: Any  # cellctl.planning.plan.Plan
    surface: Any  # cellctl.perception.surface.Surface
    files: dict[str, str]
    seconds: float


def plan_job(req: PlanRequest) -> PlanResult:
    """The whole offline computation: captures to plan files. Runs in the worker."""
    from cellctl.perception.pipeline import check_fit, perceive
    from cellctl.planning.measured import with_measured_figures
    from cellctl.planning.outputs import write_plan_files
    from cellctl.planning.planner import PlanParams, plan_surface

    t0 = time.perf_counter()
    result = perceive(req.captures, req.config.perception, req.prompts)
    check_fit(result.surface, req.config.perception)
    plan = plan_surface(result.surface, PlanParams.from_config(req.config))
    plan = with_measured_figures(plan, result.measured)  # the plan's figures against the data too (#18.4)
    files = write_plan_files(plan, req.out_dir, req.config, result.cloud, req.title)
    return PlanResult(plan, result.surface, {k: str(v) for k, v in files.items()}, time.perf_counter() - t0)


def _serve(conn, log_args: dict) -> None:
    from pathlib import Path as _Path

    import cellctl.perception.pipeline  # noqa: F401  (import the heavy libraries before work arrives)
    import cellctl.planning.outputs  # noqa: F401

    log.configure(log_args["level"], "json" if log_args["fmt"] == "auto" else log_args["fmt"],
                  file=_Path(log_args["file"]) if log_args["file"] else None)

    try:
        conn.send(("ready", None))
    except (BrokenPipeError, OSError):  # the daemon closed before the worker was up: nothing to do
        return
    while True:
        try:
            req = conn.recv()
        except (EOFError, OSError):
            return
        if req is None:
            return
        try:
            conn.send(("ok", plan_job(req)))
        except CellError as exc:
            conn.send(("refused", exc))
        except Exception as exc:  # report, never die silently: the daemon decides
            conn.send(("error", f"{type(exc).__name__}: {exc}\n{traceback.format_exc()}"))


class Interrupted(Exception):
    """The caller gave up waiting (the job left Execute); the worker was killed."""


class PlanWorker:
    def __init__(self) -> None:
        self._proc: mp.Process | None = None
        self._conn = None
        self._lock = threading.Lock()

    def start(self) -> None:
        """Spawn the worker (if it is not running); call it early, so that its imports are done
        by the time a plan is wanted. ``run`` starts it too."""
        with self._lock:
            if self._proc is None or not self._proc.is_alive():
                ctx = mp.get_context("spawn")
                parent, child = ctx.Pipe()
                self._proc = ctx.Process(target=_serve, args=(child, log.current()), name="cellctl-planner",
                                         daemon=True)
                self._proc.start()
                child.close()
                self._conn = parent

    def run(self, req: PlanRequest, keep_going: Callable[[], bool], timeout: float = 600.0) -> PlanResult:
        """Plan in the worker; ``keep_going`` is polled, and a False kills the worker."""
        self.start()
        conn = self._conn
        deadline = time.monotonic() + timeout
        try:
            conn.send(req)
        except (BrokenPipeError, OSError) as exc:
            self.close()
            raise CellError(f"planner worker is gone: {exc}") from None
        while True:
            if not keep_going():
                self.kill()
                raise Interrupted("planning interrupted")
            if time.monotonic() > deadline:
                self.kill()
                raise CellError(f"planning took longer than {timeout:g} s")
            if conn.poll(0.05):
                try:
                    kind, value = conn.recv()
                except (EOFError, OSError):
                    self.close()
                    raise CellError("planner worker died while planning (see the log)") from None
                if kind == "ready":
                    continue
                if kind == "ok":
                    return value
                if kind == "refused":
                    raise value
                _log.error("planner worker error", error=value)
                raise CellError(f"planning failed: {value.splitlines()[0]}")

    def kill(self) -> None:
        with self._lock:
            if self._proc is not None and self._proc.is_alive():
                self._proc.kill()
        self.close()

    def close(self) -> None:
        with self._lock:
            proc, conn = self._proc, self._conn
            self._proc = self._conn = None
        if conn is not None:
            try:
                conn.send(None)
            except (BrokenPipeError, OSError):
                pass
            conn.close()
        if proc is not None:
            proc.join(timeout=5.0)
            if proc.is_alive():
                proc.kill()
                proc.join(timeout=2.0)
