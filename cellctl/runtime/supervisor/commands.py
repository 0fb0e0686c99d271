"""Operator commands: one entry point for the HMI, the CLI and tests, each command answered at once
(long work happens on the sequencer), every one journaled with its operator and times, and every
refusal carrying a code (:class:`cellctl.core.vocab.Refusal`) as well as a sentence."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import structlog

from cellctl.core.errors import CellError, CommandRefused
from cellctl.core.vocab import LINK_CAUSES, Cause, Command, Decision, Event, Mode, Operator, Refusal, State
from cellctl.core.vocab import TileState as T
from cellctl.runtime.jobspec import JobSpec
from cellctl.runtime.supervisor.context import CellContext
from cellctl.runtime.supervisor.devices import quiet

_log = structlog.get_logger(__name__)

RESUMING = (Command.START, Command.UNHOLD, Command.UNSUSPEND)
LOADABLE = frozenset({State.IDLE, State.STOPPED, State.COMPLETE, State.ABORTED})


class Commands:
    def __init__(self, ctx: CellContext, jobs, acting, internal_error: Callable[[str, BaseException], None]):
        self.ctx = ctx
        self.jobs = jobs
        self.acting = acting
        self._internal_error = internal_error
        jobs = self.jobs
        self._handlers: dict[Operator, Callable[[dict, str], str]] = {
            **{o: (lambda a, op, c=o.packml: self._packml(c)) for o in Operator if o.packml is not None},
            Operator.LOAD: lambda a, op: self._load(a),
            Operator.RESUME: lambda a, op: self._resume(a),
            Operator.APPROVE: lambda a, op: jobs.approve(True, None, _revision(a)),
            Operator.REJECT: lambda a, op: jobs.approve(False, str(a.get("reason") or ""), _revision(a)),
            Operator.DECIDE: lambda a, op: self._decide(a),
            Operator.MODE: lambda a, op: self._mode(a),
            Operator.EXCLUDE: lambda a, op: jobs.exclude(_numbers(a), op, _revision(a)),
            Operator.KEEPOUT: lambda a, op: jobs.edit_keepouts(list(a.get("add") or []), _indexes(a), op),
            Operator.REPLAN: lambda a, op: jobs.request_replan(f"asked by {op}"),
            Operator.REREGISTER: lambda a, op: self._reregister(op),
        }

    def _job_id(self) -> str | None:
        return self.jobs.job.id if self.jobs.job else None

    def _log(self, operator: str, name: str, args: Any, ok: bool, message: str, received: float,
             code: str | None = None) -> None:
        answered = time.time()
        quiet(self.ctx.journal.event, self._job_id(), Event.COMMAND,
              f"{operator}: {name} -> {'ok' if ok else 'refused'}: {message}",
              {"operator": operator, "command": name, "args": args, "ok": ok, "message": message, "code": code,
               "received": received, "answered": answered, "state": self.ctx.machine.state.label}, True, received)
        self.ctx.emit("event", {"kind": Event.COMMAND, "operator": operator, "command": name, "ok": ok,
                                "message": message, **({"code": code} if code else {})})

    def run(self, name: str, args: dict | None = None, operator: str = "local") -> dict:
        """Answer one command: ``{"ok": True, "message", "state", "job"}`` or ``{"ok": False, "error",
        "code", "state"}``. A bug in a handler refuses the command and never leaves a stop half done."""
        received = time.time()
        args = args or {}
        try:
            command = Operator(name)
        except ValueError:
            msg = f"unknown command {name!r}; known: {', '.join(sorted(Operator))}"
            self._log(operator, str(name), args, False, msg, received, Refusal.UNKNOWN)
            return {"ok": False, "error": msg, "code": Refusal.UNKNOWN}
        state = lambda: self.ctx.machine.state.label
        if not isinstance(args, dict):
            msg = f"{name}: arguments must be an object"
            self._log(operator, name, args, False, msg, received, Refusal.INVALID)
            return {"ok": False, "error": msg, "code": Refusal.INVALID, "state": state()}
        try:
            message = self._handlers[command](args, operator)
        except CommandRefused as exc:
            self._log(operator, name, args, False, str(exc), received, exc.code)
            return {"ok": False, "error": str(exc), "code": exc.code, "state": state()}
        except CellError as exc:
            self._log(operator, name, args, False, str(exc), received, Refusal.STATE)
            return {"ok": False, "error": str(exc), "code": Refusal.STATE, "state": state()}
        except Exception as exc:  # a bug: refuse the command, and never leave a stop half done
            self._internal_error(f"command {name}", exc)
            if command in (Operator.ABORT, Operator.STOP, Operator.SUSPEND, Operator.HOLD):
                self.ctx.safety.safe_stop(f"{name} command failed")
                quiet(self.ctx.machine.command, Command.ABORT)
            msg = f"internal error: {type(exc).__name__}: {exc}"
            self._log(operator, name, args, False, msg, received, Refusal.INTERNAL)
            return {"ok": False, "error": msg, "code": Refusal.INTERNAL, "state": state()}
        self._log(operator, name, args, True, message, received)
        return {"ok": True, "message": message, "state": state(), "job": self._job_id()}

    # --- PackML commands --------------------------------------------------------------------------------
    def _packml(self, cmd: Command) -> str:
        ctx = self.ctx
        state = ctx.machine.state
        label = cmd.label
        if cmd == Command.START:
            why = self.jobs.why_no_start()
            if why:
                raise CommandRefused(f"{label} refused: {why}", Refusal.NO_JOB)
            if ctx.machine.mode == Mode.MANUAL:
                raise CommandRefused(f"{label} refused: unit mode is Manual", Refusal.MODE)
        if cmd in RESUMING and state in (State.IDLE, State.HELD, State.SUSPENDED):
            blocked = self._after_fresh_reading(self.resume_block)
            if blocked:
                raise CommandRefused(f"{label} refused: {blocked[1]}", Refusal.INTERLOCK)
        if cmd == Command.CLEAR and state == State.ABORTED:
            blocked = self._after_fresh_reading(self.acting.clear_block)
            if blocked:
                raise CommandRefused(f"{label} refused: {blocked[1]} (clear the cause first)", Refusal.INTERLOCK)
        if cmd in (Command.ABORT, Command.SUSPEND) and state not in (State.ABORTING, State.ABORTED):
            if cmd == Command.ABORT or state == State.EXECUTE:
                ctx.safety.safe_stop(f"{label} command")
        new = ctx.machine.command(cmd)
        ctx.notify()
        return f"{label} accepted: state is {new.label}"

    def _after_fresh_reading(self, check: Callable[[], tuple[Cause, str] | None]) -> tuple[Cause, str] | None:
        """``check()``; when it refuses, once more on a reading taken after the command arrived (the
        operator saw the cause go away a moment before the monitor did)."""
        blocked = check()
        if blocked is None:
            return None
        self.ctx.await_readings()
        return check()

    def resume_block(self) -> tuple[Cause, str] | None:
        """Why Start, Unhold or Unsuspend must be refused now: interlocks not OK (the door lock is
        taken by the acting state itself), no fresh reading, a lost link or a laser fault."""
        monitor = self.ctx.monitor
        reading = monitor.latest
        if reading is None or time.monotonic() - monitor.latest_at > self.ctx.config.interlocks.stale_after * 5:
            return Cause.STALE_READING, "no fresh interlock reading"
        failed = [n for n in reading.failed() if n != Cause.DOOR_LOCKED]
        if failed:
            return Cause(failed[0]), f"interlock not OK: {', '.join(failed)}"
        if monitor.laser_fault:
            return Cause.LASER_FAULT, f"laser fault: {monitor.laser_fault}"
        links = sorted(c for c in monitor.conditions if c in LINK_CAUSES)
        if links:
            return Cause(links[0]), monitor.conditions[links[0]]
        return None

    # --- job commands -------------------------------------------------------------------------------------
    def _require_state(self, what: str, states: frozenset[State]) -> None:
        if self.ctx.machine.state not in states:
            raise CommandRefused(f"{what} refused: state is {self.ctx.machine.state.label}", Refusal.STATE)

    def _load(self, args: dict) -> str:
        self._require_state("Load", LOADABLE)
        raw = args.get("job", {k: v for k, v in args.items() if k in JobSpec.model_fields})
        return self.jobs.load(JobSpec.parse(raw))

    def _resume(self, args: dict) -> str:
        self._require_state("Resume", LOADABLE)
        job_id = args.get("job")
        if not isinstance(job_id, str):
            raise CommandRefused("resume: needs 'job', the id of a job in the journal", Refusal.INVALID)
        try:
            reopened = self.jobs.reopen(job_id)
        except CellError as exc:
            raise CommandRefused(f"Resume refused: {exc}", Refusal.NOT_FOUND) from None
        if not reopened:
            raise CommandRefused(f"Resume refused: job {job_id} is a calibration run: start a new one", Refusal.STATE)
        if args.get("reregister"):
            self.jobs.ask_reregister("resume")
        return f"job {job_id} reopened at phase {self.jobs.job.phase}"

    def _reregister(self, operator: str) -> str:
        self._require_state("Reregister", LOADABLE | {State.HELD, State.SUSPENDED})
        return self.jobs.ask_reregister(operator)

    def _decide(self, args: dict) -> str:
        job = self.jobs.job
        if job is None:
            raise CommandRefused("decide refused: no job loaded", Refusal.NO_JOB)
        number, decision = args.get("tile"), args.get("decision")
        if not isinstance(number, int) or isinstance(number, bool):
            raise CommandRefused("decide: 'tile' must be the tile's number as plan.png and status show it "
                                 "(an integer)", Refusal.INVALID)
        if decision not in set(Decision):
            raise CommandRefused("decide: 'decision' must be 'refire' or 'skip'", Refusal.INVALID)
        rec = job.ledger.get(number)
        if rec is None:
            raise CommandRefused(f"decide refused: job has no tile #{number}", Refusal.NOT_FOUND)
        if rec.state != T.IN_DOUBT:
            raise CommandRefused(f"decide refused: tile #{number} is {rec.state}, not in doubt", Refusal.STATE)
        new = T.PLANNED if decision == Decision.REFIRE else T.SKIPPED
        job.ledger.set(number, new, f"tile #{number} ({rec.tile_id}) in doubt: operator chose {decision}", durable=True)
        self.ctx.notify()
        return f"tile #{number} will be {'fired again' if decision == Decision.REFIRE else 'skipped'}"

    def _mode(self, args: dict) -> str:
        name = str(args.get("mode", "")).upper()
        if name not in Mode.__members__:
            raise CommandRefused(f"mode: must be one of {', '.join(m.label for m in Mode)}", Refusal.INVALID)
        self.ctx.machine.set_mode(Mode[name])
        return f"unit mode is {Mode[name].label}"


def _revision(args: dict) -> int | None:
    r = args.get("revision")
    if r is not None and (not isinstance(r, int) or isinstance(r, bool) or r < 0):
        raise CommandRefused("'revision' must be the plan revision shown with the plan (an integer)", Refusal.INVALID)
    return r


def _numbers(args: dict) -> list[int]:
    tiles = args.get("tiles")
    if not isinstance(tiles, list) or not tiles or not all(isinstance(n, int) and not isinstance(n, bool) for n in tiles):
        raise CommandRefused("exclude: 'tiles' must be a list of tile numbers as plan.png shows them", Refusal.INVALID)
    return tiles


def _indexes(args: dict) -> list[int]:
    remove = args.get("remove") or []
    if not isinstance(remove, list) or not all(isinstance(i, int) and not isinstance(i, bool) for i in remove):
        raise CommandRefused("keepout: 'remove' must be a list of zone indexes", Refusal.INVALID)
    return remove
