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
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import structlog

from cellctl.core.errors import CellError
from cellctl.runtime import log

_log = structlog.get_logger(__name__)


@dataclass(frozen=True)
class PlanRequest:
    captures: list  # drivers.base.Capture
    config: Any  # CellConfig
    prompts: list
    out_dir: str
    title: str
    keepouts: Any = ()  # the job's keep-out zones, in their JSON form (cellctl.planning.keepout)
    views: str = "off"  # further views: "off", "propose" (ask for them), "final" (refuse what is unseen)


@dataclass(frozen=True)
class ReregisterRequest:
    """A rescan of a job's part (re-clamped, or bumped) to register to the job's plan."""

    captures: list
    config: Any
    prompts: list
    plan: Any  # cellctl.planning.plan.Plan
    done: frozenset  # (tile id, pass) of the tiles done or skipped: they stay where they were

    def run(self) -> tuple[Any, Any, Any]:
        """(the plan with the remaining tiles moved with the part, the registration, the new surface)."""
        from cellctl.calibration.reregister import move_tiles, register_plan
        from cellctl.perception.pipeline import perceive

        surface = perceive(self.captures, self.config.perception, self.prompts).surface
        reg = register_plan(self.plan, surface)
        return move_tiles(self.plan, reg, set(self.done)), reg, surface


@dataclass(frozen=True)
class InspectRequest:
    """After a pass over layer ``layer`` (``pass_`` 0: before the layer's first pass) of a job's
    stack: judge the part from ``captures`` and plan the next pass over what is left."""

    captures: list
    config: Any
    prompts: list
    stack: str
    layer: int
    pass_: int
    fired: Any  # the plan the pass fired (its outline is the part's)
    first_number: int  # where the next plan's tile numbers start in the job
    out_dir: str
    title: str
    surface: Any = None  # the job's surface model; None (after a restart): made again from the captures
    before: list = ()  # the job's first scan, to learn the part's own shading from

    def run(self) -> dict[str, Any]:
        from dataclasses import replace
        from pathlib import Path

        from cellctl.inspection.classify import InspectParams, References
        from cellctl.inspection.picture import draw_residue
        from cellctl.inspection.rework import inspect_pass, max_clip_vertices, part_domain, plan_digest
        from cellctl.perception.pipeline import perceive
        from cellctl.planning.outputs import write_plan_files
        from cellctl.planning.planner import PlanParams

        t0 = time.perf_counter()
        config = self.config
        surface = self.surface if self.surface is not None else perceive(
            self.captures, config.perception, self.prompts).surface
        refs = References.from_stack(config, self.stack)
        layer = config.stacks[self.stack].layers[self.layer]
        follows = {"sha256": plan_digest(self.fired), "kind": self.fired.kind,
                   "layer": self.fired.meta.get("layer", refs.names[0]), "pass": self.fired.meta.get("pass", 1)}
        result = inspect_pass(surface, self.captures, refs, self.layer, InspectParams.from_config(config),
                              PlanParams.from_config(config), pass_=self.pass_, follows=follows, before=self.before,
                              domain=part_domain(self.fired, surface), recipe=layer.recipe,
                              max_vertices=max_clip_vertices(config), keepouts=self.fired.keepouts)
        plan = result.plan
        if plan is not None:
            plan = replace(plan, meta={**plan.meta, "stack": self.stack, "layer": layer.name, "layer_index": self.layer,
                                       "pass": self.pass_ + 1, "recipe": layer.recipe,
                                       "first_number": self.first_number})
        out = Path(self.out_dir)
        out.mkdir(parents=True, exist_ok=True)
        files = {"residue": str(draw_residue(result.residue, out / "residue.png", plan, self.fired))}
        if plan is not None:
            files.update({k: str(v) for k, v in write_plan_files(plan, out, config, title=self.title).items()})
        return {"plan": plan, "summary": result.summary(), "final": result.final, "files": files,
                "surface": surface, "seconds": time.perf_counter() - t0}


@dataclass(frozen=True)
class PlanResult:
    plan: Any  # cellctl.planning.plan.Plan; None while further views are wanted
    surface: Any  # cellctl.perception.surface.Surface
    files: dict[str, str]
    seconds: float
    views: tuple = ()  # (eye, target, T_base_camera, what it is for) of each view wanted first


def plan_job(req: PlanRequest) -> PlanResult:
    """The whole offline computation: captures to plan files. Runs in the worker."""
    from cellctl.planning.from_captures import plan_captures
    from cellctl.planning.outputs import write_plan_files

    t0 = time.perf_counter()
    done = plan_captures(req.captures, req.config, req.prompts, req.keepouts or (), "job.keepouts", views=req.views)
    if done.plan is None:
        wanted = tuple((p.eye.tolist(), p.target.tolist(), p.T_base_camera.tolist(),
                        f"{p.reason}: sees {p.sees_missing * 1e4:.1f} cm2 not seen well")
                       for p in done.proposals)
        return PlanResult(None, done.perception.surface, {}, time.perf_counter() - t0, wanted)
    files = write_plan_files(done.plan, req.out_dir, req.config, done.perception.cloud, req.title)
    return PlanResult(done.plan, done.perception.surface, {k: str(v) for k, v in files.items()},
                      time.perf_counter() - t0)


def _serve(conn, log_args: dict) -> None:
    from pathlib import Path as _Path

    import scipy.ndimage  # noqa: F401  (the gap search labels with it)

    import cellctl.perception.pipeline
    import cellctl.planning.outputs
    import cellctl.planning.planner  # noqa: F401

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
            conn.send(("ok", req.run() if isinstance(req, (ReregisterRequest, InspectRequest)) else plan_job(req)))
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

    def run(self, req: PlanRequest | ReregisterRequest | InspectRequest, keep_going: Callable[[], bool], timeout: float = 600.0) -> Any:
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
                self.start()  # a fresh worker imports while the cell recovers: the next plan finds it warm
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
