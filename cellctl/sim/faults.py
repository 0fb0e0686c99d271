"""Fault schedules and fault-injection runs: `cellctl sim --faults FILE`.

A schedule is a TOML file of ``[[fault]]`` tables, each a fault kind, one trigger and what the
operator does about it::

    [run]
    name = "door mid-tile"          # optional
    timeout = 300                   # real seconds for the whole run

    [[fault]]
    kind = "door_open"              # one of FAULT_KINDS
    at_tile = 3                     # trigger: while tile #3 (its number in plan.png) fires ...
    delay = 0.5                     # ... this many simulated seconds after its emission starts
    duration = 2.0                  # simulated seconds; left out: until the recovery clears it
    recovery = "unsuspend"          # auto | none | commands joined by '+', e.g. "clear+reset+start"
    decide = "skip"                 # for tiles left in doubt: skip | refire

Other triggers: ``at = 1.5`` (simulated seconds after the Start command) and ``phase = "scan"``
(as the job enters that phase). ``daemon_kill`` kills the daemon process with SIGKILL at its
trigger and starts a new one on the same journal.

The run keeps the simulated devices in this process, with their ground truth, and the daemon in a
child process (:mod:`cellctl.sim.process`). For each fault it reports when the fault began, when cellctl
commanded emission off and robot stop, when the beam was really off, the state reached, the tiles
left in doubt and what the recovery did; then it checks, from the fakes: no emission started while
a fault that forbids it was active, every emission started with the robot settled at a planned
tile, no tile fired more often than once plus the refires an operator chose, the tile that was
firing when the daemon was killed is in doubt after the restart and not fired again unless the
schedule says refire, and the job ended as configured (Complete, or where a ``recovery = "none"``
left it).

Nothing here imports ``fakes`` statically: they are opened through the driver registry.
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from cellctl.core.errors import CellError, ConfigError
from cellctl.core.vocab import Refusal
from cellctl.runtime import log
from cellctl.runtime.config import LoadedConfig, format_error, read_toml

_log = log.get(__name__)


@dataclass(frozen=True)
class FaultKind:
    device: str  # which fake takes it ("process" for daemon_kill)
    fake: str  # the fake's own fault name
    causes: tuple[str, ...]  # the reactions keys it trips
    blocks_emission: bool  # while it lasts, no emission may start


FAULT_KINDS: dict[str, FaultKind] = {
    "door_open": FaultKind("enclosure", "door_open", ("door_closed", "door_locked"), True),
    "estop": FaultKind("enclosure", "estop", ("estop_ok",), True),
    "fume_fail": FaultKind("enclosure", "fume_fail", ("fume_extraction_ok",), True),
    "air_low": FaultKind("enclosure", "air_low", ("air_pressure_ok",), True),
    "laser_fault": FaultKind("laser", "laser_fault", ("laser_fault",), True),
    "laser_no_reply": FaultKind("laser", "laser_no_reply", ("laser_timeout",), True),
    "plc_link_down": FaultKind("enclosure", "plc_link_down", ("device_link",), True),
    "robot_protective_stop": FaultKind("robot", "robot_protective_stop", ("robot_protective_stop",), True),
    "robot_link_down": FaultKind("robot", "robot_link_down", ("device_link",), True),
    "camera_timeout": FaultKind("camera", "camera_timeout", ("camera_timeout",), False),
    "move_stall": FaultKind("robot", "move_stall", ("move_timeout",), True),
    # the source reports back a power set-point and repetition rate other than those written
    "recipe_mismatch": FaultKind("laser_source", "recipe_mismatch", ("recipe_mismatch",), True),
    "daemon_kill": FaultKind("process", "", (), False),
}

PHASES = ("interlocks", "scan", "plan", "approval", "tiles")
RECOVERY_COMMANDS = ("unsuspend", "unhold", "clear", "reset", "start")
REACTION_STATE = {"suspend": "Suspended", "hold": "Held", "abort": "Aborted"}
STANDSTILL = ("Suspended", "Held", "Aborted", "Stopped", "Idle", "Complete")


class FaultSpec(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    kind: Literal[tuple(FAULT_KINDS)]  # type: ignore[valid-type]
    at: float | None = Field(None, ge=0)  # simulated seconds after Start
    at_tile: int | None = Field(None, ge=1)  # tile number, from 1, as plan.png and the journal show it
    phase: Literal[PHASES] | None = None  # type: ignore[valid-type]
    delay: float | None = Field(None, ge=0)  # simulated seconds after the trigger event
    duration: float | None = Field(None, gt=0)  # simulated seconds; None: until the recovery clears it
    recovery: str = "auto"
    decide: Literal["skip", "refire"] = "skip"

    @model_validator(mode="after")
    def _one_trigger(self) -> "FaultSpec":
        given = [k for k in ("at", "at_tile", "phase") if getattr(self, k) is not None]
        if len(given) != 1:
            raise ValueError(f"needs exactly one trigger of at, at_tile, phase; got {', '.join(given) or 'none'}")
        if self.kind == "daemon_kill" and self.duration is not None:
            raise ValueError("daemon_kill takes no duration (the daemon is restarted at once)")
        if self.recovery not in ("auto", "none"):
            bad = [c for c in self.recovery.split("+") if c not in RECOVERY_COMMANDS]
            if bad:
                raise ValueError(f"recovery: {bad[0]!r} is not auto, none or one of {', '.join(RECOVERY_COMMANDS)} "
                                 "joined by '+'")
        return self

    def delay_or(self, default: float) -> float:
        return self.delay if self.delay is not None else default

    def trigger(self) -> str:
        if self.at is not None:
            return f"at {self.at:g} s"
        if self.at_tile is not None:
            return f"tile #{self.at_tile}"
        return f"phase {self.phase}"


class RunSection(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    name: str = ""
    timeout: float = Field(600.0, gt=0)  # real seconds for the whole run
    set: tuple[str, ...] = ()  # config overrides (KEY=VALUE) this schedule needs, after the command line's


class FaultSchedule(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    run: RunSection = RunSection()
    fault: tuple[FaultSpec, ...] = Field(min_length=1)

    def check_tiles(self, tiles: int, source: str = "fault schedule") -> None:
        """Refuse a fault set to trigger on a tile the plan does not have, before the job runs."""
        for i, f in enumerate(self.fault):
            if f.at_tile is not None and f.at_tile > tiles:
                raise ConfigError(f"{source}: fault.{i}.at_tile: tile #{f.at_tile}, but the plan has {tiles} "
                                  f"tile{'s' if tiles != 1 else ''} (#1..#{tiles})")


def load_schedule(path: str | Path) -> FaultSchedule:
    """Read and validate a schedule; errors name the file, the fault and the key, on one line."""
    p = Path(path)
    data = read_toml(p, "fault schedule")
    try:
        return FaultSchedule.model_validate(data)
    except ValidationError as exc:
        errors = exc.errors()
        more = f" (and {len(errors) - 1} more)" if len(errors) > 1 else ""
        raise ConfigError(f"{p}: {format_error(errors[0])}{more}") from None


# --- the run -------------------------------------------------------------------------------------------
class _Triggered:
    def __init__(self, index: int, spec: FaultSpec):
        self.index = index
        self.spec = spec
        self.t0: float | None = None  # real instant the fault became active (the kill, for daemon_kill)
        self.end: float | None = None
        self.armed = False  # injected (or the kill scheduled)
        self.handled = False
        self.result: dict[str, Any] = {"fault": index, "kind": spec.kind, "trigger": spec.trigger()}
        # daemon_kill at a tile: the shot and tile it caught, and the event that lets the daemon's
        # fire() call return once the kill is done (it is held until then: see FaultRun._on_fire)
        self.shot: Any = None
        self.seq: int | None = None
        self.killed = threading.Event()


class FaultRun:
    """One job on the simulated cell with a fault schedule; :meth:`run` returns the report."""

    def __init__(self, loaded: LoadedConfig, overrides: list[str], schedule: FaultSchedule, out_dir: Path, *,
                 journal_path: Path | None = None, plan: str | None = None, name: str = "fault run",
                 say: Callable[[str], None] | None = None):
        if loaded.config.sim.servers:
            raise ConfigError("a fault run drives the fakes directly: leave sim.servers empty "
                              f"(got {', '.join(loaded.config.sim.servers)})")
        self.loaded = loaded
        self.config = loaded.config
        self.overrides = overrides
        self.schedule = schedule
        self.out = Path(out_dir)
        self.journal_path = journal_path or self.out / "journal.sqlite"
        self.plan = plan
        self.name = name
        self.say = say or (lambda s: None)
        self.scale = max(self.config.sim.time_scale, 0.0)
        self.faults = [_Triggered(i, s) for i, s in enumerate(schedule.fault)]
        self.decisions: dict[int, list[str]] = {}  # seq -> decisions made, in order
        self.problems: list[str] = []
        self.kills: list[dict[str, Any]] = []
        self.poses: list[list[float]] | None = None
        self.t_start = 0.0
        self.stop_after: _Triggered | None = None  # a fault whose recovery is "none"
        self.records: dict[int, list[dict]] = {}  # daemon start number -> its fault records
        self._events_after = 0  # the last journal event id the run has looked at

    def real(self, sim_seconds: float) -> float:
        return sim_seconds * self.scale

    # --- set-up --------------------------------------------------------------------------------------
    def run(self) -> dict[str, Any]:
        from cellctl.runtime.supervisor import Devices
        from cellctl.sim.process import DEVICE_KINDS, SimDaemon, WorldServer
        from drivers.registry import DriverContext
        from fakes.world import SimWorld

        self.out.mkdir(parents=True, exist_ok=True)
        ctx = DriverContext(self.loaded.base_dir)
        self.devices = Devices(self.config, ctx)
        self.world = SimWorld.of(ctx, self.config.sim)
        self.laser = self.devices.laser
        server = WorldServer({k: getattr(self.devices, k) for k in DEVICE_KINDS})
        server.on_call = self._on_device_call
        server.start()
        self.daemon = SimDaemon(server, self.loaded.path, self.overrides, self.out, self.journal_path,
                                self.out / "daemon-output.log")
        t0 = time.monotonic()
        final = "not started"
        try:
            self.say(f"starting the simulated daemon (pid {self.daemon.pid or '?'})")
            self.daemon.start()
            final = self._job(self.schedule.run.timeout)
            report = self.daemon.call("report")
            status = self.daemon.call("status")
            self.final_tiles = self.tiles()
            self._faults()
        finally:
            try:
                self.daemon.stop()
            finally:
                server.stop()
                self.devices.close()
        return self._report(final, report, status, time.monotonic() - t0)

    # --- helpers ---------------------------------------------------------------------------------------
    def status(self) -> dict[str, Any]:
        return self.daemon.call("status")

    def command(self, name: str, **args) -> dict[str, Any]:
        reply = self.daemon.call("command", name=name, args=args)
        self.say(f"  {name} {json.dumps(args) if args else ''}-> {'ok' if reply['ok'] else reply['error']}")
        return reply

    def command_until(self, name: str, timeout: float = 5.0, **args) -> dict[str, Any]:
        """An operator command, repeated while refused (a fresh reading may still be on its way)."""
        deadline = time.monotonic() + timeout
        while True:
            reply = self.daemon.call("command", name=name, args=args)
            # a refusal for the state will not change by waiting; one for a reading may
            if reply["ok"] or reply.get("code") != Refusal.INTERLOCK or time.monotonic() > deadline:
                self.say(f"  {name} {json.dumps(args) if args else ''}-> {'ok' if reply['ok'] else reply['error']}")
                return reply
            time.sleep(0.02)

    def wait_state(self, states, timeout: float) -> str:
        deadline = time.monotonic() + timeout
        while True:
            st = self.status()["state"]
            if st in states or time.monotonic() > deadline:
                return st
            time.sleep(0.003)

    def _faults(self) -> list[dict]:
        """The current daemon's fault records, kept per daemon for the report."""
        records = self.daemon.call("faults")
        self.records[self.daemon.starts] = records
        return records

    def tiles(self) -> list[tuple[int, str, int]]:
        return self.daemon.call("tiles")

    def shot_tile(self, shot) -> int | None:
        if self.poses is None or shot.pose is None:
            return None
        best, best_d = None, 0.002
        for seq, p in enumerate(self.poses, start=1):
            d = sum((a - b) ** 2 for a, b in zip(p[:3], shot.pose[:3])) ** 0.5
            if d <= best_d:
                best, best_d = seq, d
        return best

    def _active_shot(self, t: float):
        for s in reversed(self.laser.shots):
            if s.start <= t and (s.end is None or s.end > t):
                return s
            if s.end is not None and s.end <= t:
                break
        return None

    # --- the job -----------------------------------------------------------------------------------------
    def _job(self, timeout: float) -> str:
        st = self.status()
        if st["state"] in ("Stopped", "Complete"):
            self.command("reset")
        if self.wait_state(("Idle",), 10.0) != "Idle":
            raise CellError(f"the cell did not reach Idle (state {self.status()['state']})")
        job = {"name": self.name}
        if self.plan:
            job["plan"] = str(self.plan)
        if not self.command("load", job=job)["ok"]:
            raise CellError("the job was not loaded")
        self.t_start = time.monotonic()
        if not self.command("start")["ok"]:
            raise CellError("the job did not start")
        for f in self.faults:
            if f.spec.at is not None:
                self._arm(f, self.t_start, self.real(f.spec.at))
        deadline = time.monotonic() + timeout
        unexpected = 0
        while time.monotonic() < deadline:
            st = self.status()
            state, phase = st["state"], st["phase"]
            if phase == "approval" and not st["approved"]:
                self.command("approve")
            if self.poses is None and phase in ("approval", "tiles", "decisions"):
                self.poses = self.daemon.call("poses")
                self.schedule.check_tiles(len(self.poses))
            # phase triggers, from the journal: a phase entered and left between two looks counts
            for entered in self._phases_entered():
                for f in self.faults:
                    if not f.armed and f.spec.phase == entered:
                        self._arm(f, time.monotonic(), self.real(f.spec.delay_or(0.0)))
            # (tile triggers are armed by _on_fire, at the tile's fire() call)
            # handling, in the order the faults began
            now = time.monotonic()
            due = sorted((f for f in self.faults if f.armed and not f.handled and f.t0 is not None and f.t0 <= now),
                         key=lambda f: f.t0)
            if due:
                self._handle(due[0])
                continue
            if self.stop_after is not None:
                return self.status()["state"]
            if phase == "decisions":
                self._decide_all(self._last_decide())
            if state == "Complete":
                if all(f.armed for f in self.faults):
                    return state
                self.problems.append("the job completed before every fault was triggered: "
                                     + ", ".join(f"#{f.index} {f.spec.kind}" for f in self.faults if not f.armed))
                return state
            if state in ("Suspended", "Held", "Aborted", "Stopped") and not any(
                    f.armed and not f.handled for f in self.faults):
                unexpected += 1
                self.problems.append(f"the job stopped in {state} with no fault of the schedule to explain it")
                if unexpected > 3:
                    return state
                self._recover(state, "auto", None)
            time.sleep(0.002)
        self.problems.append(f"the run did not finish within {timeout:g} s")
        return self.status()["state"]

    def _phases_entered(self) -> list[str]:
        events = self.daemon.call("events", after=self._events_after, kinds=["phase", "job"])
        if events:
            self._events_after = events[-1][0]
        return [message.split(" ", 1)[1] for _, _, kind, message, _ in events if kind == "phase"]

    def _on_device_call(self, kind: str, method: str, result: tuple[str, Any]) -> None:
        """On the world server's thread, after each device call of the daemon, before its reply."""
        if kind == "laser" and method == "fire" and result[0] == "ok":
            self._on_fire()

    def _on_fire(self) -> None:
        """A tile's emission has just started (the fake laser's fire() returned, the daemon waits for
        the reply): arm the faults triggered at this tile, from this instant. A daemon_kill is done
        while the call is held, so the daemon is killed with the tile firing whatever the load."""
        shot = self.laser.shots[-1] if self.laser.shots else None
        if shot is None:
            return
        if self.poses is None:
            self.poses = self.daemon.call("poses")
        seq = self.shot_tile(shot)
        if seq is None:
            return
        default = 0.25 * self.config.laser.tile_time
        for f in self.faults:
            if f.armed or f.spec.at_tile != seq:
                continue
            delay = self.real(f.spec.delay_or(default))
            if f.spec.kind != "daemon_kill":
                self._arm(f, shot.start, delay)
                continue
            f.shot, f.seq = shot, seq
            wait = shot.start + delay - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            f.t0 = time.monotonic()  # due now: the run's loop kills the daemon
            f.armed = True
            if not f.killed.wait(max(30.0, self._reaction_timeout())):
                self.problems.append(f"fault #{f.index} daemon_kill: the run did not kill the daemon while "
                                     f"tile #{seq} fired")

    def _last_decide(self) -> str:
        handled = [f for f in self.faults if f.handled]
        return handled[-1].spec.decide if handled else "skip"

    def _arm(self, f: _Triggered, base: float, delay_real: float) -> None:
        f.armed = True
        kind = FAULT_KINDS[f.spec.kind]
        if f.spec.kind == "daemon_kill":
            f.t0 = base + delay_real
            return
        start_sim = max(0.0, (base + delay_real - time.monotonic()) / self.scale) if self.scale > 0 else 0.0
        device = getattr(self.devices, kind.device)
        f.t0 = device.faults.inject(kind.fake, at=start_sim, duration=f.spec.duration)
        window = device.faults.window(kind.fake)
        f.end = window[1] if window else None
        f.result["at_s"] = round(f.t0 - self.t_start, 4)
        self.say(f"fault #{f.index} {f.spec.kind} ({f.spec.trigger()}) at {f.t0 - self.t_start:.3f} s")

    # --- one fault ---------------------------------------------------------------------------------------
    def _reaction_timeout(self) -> float:
        lim, laser = self.config.limits, self.config.laser
        return 2.0 + max(self.scale, 0.01) * (lim.move_timeout + laser.fire_timeout + 10.0)

    def _handle(self, f: _Triggered) -> None:
        f.handled = True
        if f.spec.kind == "daemon_kill":
            self._handle_kill(f)
            return
        r = f.result
        kind = FAULT_KINDS[f.spec.kind]
        t0 = f.t0
        assert t0 is not None
        self.laser.emitting()  # the fake updates lazily: looking makes it notice
        shot = self._active_shot(t0)
        r["emitting_at_trigger"] = shot is not None
        r["tile_at_trigger"] = self.shot_tile(shot) if shot is not None else None
        # the reaction
        state = self.wait_state(STANDSTILL, self._reaction_timeout())
        r["state_reached"] = state
        records = [x for x in self._faults() if x["t_detected"] >= t0 - 0.002]
        if records:
            first = records[0]
            r["cause"] = first["cause"]
            r["reaction"] = first["reaction"]
            r["detected_ms"] = _ms(first["t_detected"] - t0)
            r["to_emission_off_ms"] = _ms(first["t_emission_off"] - t0)
            r["to_robot_stop_ms"] = _ms(first["t_robot_stop"] - t0)
        else:
            r["cause"] = None
        if shot is not None:
            end = self._wait_shot_end(shot, 2.0)
            r["emission_ended_ms"] = _ms(end - t0) if end is not None else None
        emitting = self.laser.emitting()
        r["emitting_after_reaction"] = emitting
        r["in_doubt"] = [seq for seq, s, _ in self.tiles() if s == "in_doubt"]
        ok, why = True, []
        expected = self._expected_state(f, r)
        r["expected_state"] = expected
        if expected is not None and state != expected:
            ok = False
            why.append(f"expected {expected}, reached {state}")
        if emitting and state != "Complete" and kind.blocks_emission:
            ok = False
            why.append("the laser was still emitting after the reaction")
        self.say(f"  -> {state}" + (f" ({r['cause']} -> {r.get('reaction')}, emission off command "
                                    f"{r['to_emission_off_ms']} ms, robot stop {r['to_robot_stop_ms']} ms)"
                                    if records else " (no trip)"))
        # recovery
        if f.spec.recovery == "none":
            r["recovery"] = ["none"]
            self.stop_after = f
            self._wait_fault_gone(f)
        else:
            r["recovery"] = self._recover(state, f.spec.recovery, f)
            if r["recovery"] and r["recovery"][-1].startswith("refused"):
                ok = False
                why.append(r["recovery"][-1])
        r["ok"] = ok
        r["problems"] = why

    def _expected_state(self, f: _Triggered, r: dict) -> str | None:
        kind = FAULT_KINDS[f.spec.kind]
        if not kind.causes:
            return None
        if f.spec.kind == "camera_timeout":
            return REACTION_STATE[self._reaction("camera_timeout")] if f.spec.phase == "scan" else None
        if f.spec.kind == "move_stall":
            return REACTION_STATE[self._reaction("move_timeout")]
        reactions = [self._reaction(c) for c in kind.causes]
        from cellctl.core.vocab import strongest

        return REACTION_STATE[strongest(reactions)]

    def _reaction(self, cause: str) -> str:
        return self.config.interlocks.reactions.get(cause, "abort")

    def _wait_shot_end(self, shot, timeout: float) -> float | None:
        deadline = time.monotonic() + timeout
        while shot.end is None and time.monotonic() < deadline:
            self.laser.emitting()  # the fake updates lazily: looking makes it notice
            time.sleep(0.0005)
        return shot.end

    def _wait_fault_gone(self, f: _Triggered) -> str:
        kind = FAULT_KINDS[f.spec.kind]
        device = getattr(self.devices, kind.device)
        if f.spec.duration is None:
            device.faults.clear(kind.fake)  # the operator puts right what was wrong
            f.end = time.monotonic()
            return "cause cleared by the run"
        while device.faults.active(kind.fake):
            time.sleep(0.002)
        return "cause ended by itself"

    def _decide_all(self, decision: str) -> list[str]:
        done = []
        for seq, s, _ in self.tiles():
            if s == "in_doubt":
                reply = self.command("decide", tile=seq, decision=decision)
                if reply["ok"]:
                    self.decisions.setdefault(seq, []).append(decision)
                    done.append(f"decide #{seq} {decision}")
        return done

    def _recover(self, state: str, recovery: str, f: _Triggered | None, decide: str = "skip") -> list[str]:
        steps: list[str] = []
        if f is not None:
            steps.append(self._wait_fault_gone(f))
            decide = f.spec.decide
        steps += self._decide_all(decide)
        if recovery == "auto":
            cmds = {"Suspended": ["unsuspend"], "Held": ["unhold"], "Aborted": ["clear", "reset", "start"],
                    "Stopped": ["reset", "start"], "Idle": ["start"]}.get(state, [])
        else:
            cmds = recovery.split("+")
        after = {"clear": ("Stopped",), "reset": ("Idle",), "start": ("Execute", "Suspended", "Held", "Complete"),
                 "unsuspend": ("Execute", "Suspended", "Complete"), "unhold": ("Execute", "Held", "Complete")}
        for c in cmds:
            reply = self.command_until(c, timeout=5.0)
            if not reply["ok"]:
                steps.append(f"refused {c}: {reply['error']}")
                self.problems.append(f"recovery {c} refused: {reply['error']}")
                return steps
            steps.append(c)
            self.wait_state(after.get(c, STANDSTILL), 10.0)
        return steps

    def _handle_kill(self, f: _Triggered) -> None:
        r = f.result
        self.laser.emitting()
        if f.shot is not None:  # at a tile: caught in its fire() call, which is held until the kill
            shot, seq = f.shot, f.seq
        else:  # at a time or a phase: whatever fires then, if anything
            shot = self._active_shot(time.monotonic())
            seq = self.shot_tile(shot) if shot is not None else None
        moving = self.devices.robot.truth()[1]
        pid = self.daemon.pid
        try:
            t_kill = self.daemon.kill()
        finally:
            f.killed.set()
        f.t0 = t_kill
        r["at_s"] = round(t_kill - self.t_start, 4)
        r["pid_killed"] = pid
        self.laser.emitting()  # the fake updates lazily: looking makes it notice a tile that ended
        r["emitting_at_trigger"] = shot is not None and (shot.end is None or shot.end > t_kill)
        r["tile_at_trigger"] = seq
        self.say(f"fault #{f.index} daemon_kill: SIGKILL pid {pid} at {t_kill - self.t_start:.3f} s"
                 + (f" while tile #{seq} was firing" if seq is not None else ""))
        if shot is not None:
            end = self._wait_shot_end(shot, 5.0)
            r["to_emission_off_ms"] = _ms(max(0.0, end - t_kill)) if end is not None else None
            r["emission_off_by"] = "the tile ended" if shot.completed else "the PLC (heartbeat lost)"
        deadline = time.monotonic() + 5.0
        while moving and self.devices.robot.truth()[1] and time.monotonic() < deadline:
            time.sleep(0.001)
        stops = [t for t in self.devices.robot.watchdog_stops if t >= t_kill]
        r["to_robot_stop_ms"] = _ms(stops[0] - t_kill) if stops else None
        r["robot_was_moving"] = moving
        shots_before = self._shots_for(seq) if seq is not None else 0
        restart_s = self.daemon.start()
        r["restart_s"] = round(restart_s, 3)
        tiles = {s: st for s, st, _ in self.tiles()}
        r["state_reached"] = self.status()["state"]
        r["in_doubt"] = [s for s, st in tiles.items() if st == "in_doubt"]
        flagged = seq is None or tiles.get(seq) == "in_doubt"
        r["firing_tile_in_doubt"] = flagged if seq is not None else None
        self.say(f"  -> restarted in {restart_s:.2f} s; state {r['state_reached']}; in doubt {r['in_doubt']}")
        self.kills.append({"fault": f.index, "tile": seq, "shots_before": shots_before, "decide": f.spec.decide})
        ok, why = True, []
        if not flagged:
            ok = False
            why.append(f"tile #{seq} was firing at the kill but is {tiles.get(seq)} after the restart")
        if self.laser.emitting():
            ok = False
            why.append("the laser was emitting after the restart")
        if f.spec.recovery == "none":
            r["recovery"] = ["restart"]
            self.stop_after = f
        else:
            r["recovery"] = ["restart"] + self._recover(r["state_reached"], f.spec.recovery, None, f.spec.decide)
        r["ok"] = ok
        r["problems"] = why

    def _shots_for(self, seq: int) -> int:
        return sum(1 for s in self.laser.shots if self.shot_tile(s) == seq)

    # --- the verdict ---------------------------------------------------------------------------------------
    def _report(self, final: str, job_report: dict, status: dict, wall: float) -> dict[str, Any]:
        checks: list[dict[str, Any]] = []

        def check(name: str, ok: bool, detail: str = "") -> None:
            checks.append({"check": name, "ok": bool(ok), "detail": detail})

        for f in self.faults:
            if not f.armed:
                check(f"fault #{f.index} {f.spec.kind} triggered", False, "its trigger never came")
            elif not f.handled:
                check(f"fault #{f.index} {f.spec.kind} handled", False, "the run ended first")
            else:
                check(f"fault #{f.index} {f.spec.kind}", f.result.get("ok", False), "; ".join(f.result.get("problems", [])))
        shots = list(self.laser.shots)
        per_tile: dict[int, list] = {}
        unmapped = 0
        for s in shots:
            seq = self.shot_tile(s)
            if seq is None:
                unmapped += 1
            else:
                per_tile.setdefault(seq, []).append(s)
        check("every emission at a planned tile's pose", unmapped == 0, f"{unmapped} emission(s) elsewhere")
        bad_start = [s for s in shots if s.truth.get("robot_moving") or not s.truth.get("permit")
                     or not s.truth.get("door_lock_requested")]
        check("every emission started with the robot still, the permit on and the door lock asked for",
              not bad_start, f"{len(bad_start)} emission(s) without")
        grace = self.config.interlocks.stale_after + 0.05
        started_in_fault = []
        for f in self.faults:
            kind = FAULT_KINDS[f.spec.kind]
            if not kind.blocks_emission or f.t0 is None or not f.handled:
                continue
            end = f.end if f.end is not None else float("inf")
            for s in shots:
                if f.t0 + grace < s.start < end:
                    started_in_fault.append((f.index, round(s.start - self.t_start, 3)))
        check("no emission started while a fault that forbids it was active", not started_in_fault,
              f"{len(started_in_fault)} emission(s): {started_in_fault[:3]}")
        journal_fired = {seq: fired for seq, _, fired in getattr(self, "final_tiles", [])}
        double = []
        for seq, ss in per_tile.items():
            refires = self.decisions.get(seq, []).count("refire")
            if len(ss) > 1 + refires:
                double.append(f"#{seq}: fired {len(ss)}x with {refires} refire(s)")
            if journal_fired and len(ss) > journal_fired.get(seq, 0):
                double.append(f"#{seq}: fired {len(ss)}x, journaled {journal_fired.get(seq, 0)}x")
        check("no tile fired twice by accident (fake laser vs journal and decisions)", not double, "; ".join(double))
        for k in self.kills:
            if k["tile"] is None:
                check(f"daemon_kill (fault #{k['fault']}) hit a firing tile", False, "no tile was firing at the kill")
                continue
            after = self._shots_for(k["tile"]) - k["shots_before"]
            want = 1 if k["decide"] == "refire" else 0
            check(f"tile #{k['tile']} firing at the kill: not fired again unless refire chosen ({k['decide']})",
                  after == want, f"fired {after}x after the restart")
        expected = "Complete"
        if self.stop_after is not None:
            expected = self.stop_after.result.get("state_reached", "?")
        check(f"job ended {expected}", final == expected, f"ended {final}")
        check("no internal error in the daemon", not status.get("internal_errors"),
              "; ".join(status.get("internal_errors", []))[:300])
        check("the laser is off at the end", not self.laser.emitting())
        for p in self.problems:
            check("run", False, p)
        passed = all(c["ok"] for c in checks)
        results = [{k: v for k, v in f.result.items() if not k.startswith("_")} for f in self.faults]
        return {"schedule": self.schedule.run.name, "passed": passed, "final_state": final,
                "expected_final_state": expected, "faults": results, "checks": checks,
                "emissions": len(shots), "daemon_starts": self.daemon.starts, "wall_seconds": round(wall, 3),
                "time_scale": self.scale, "job": job_report,
                "fault_records": [{k: v for k, v in rec.items() if not k.startswith("t_")}
                                  for n in sorted(self.records) for rec in self.records[n]]}


def _ms(seconds: float) -> float:
    return round(seconds * 1000.0, 3)
