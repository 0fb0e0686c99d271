"""Safety invariants under random operator commands and injected faults (hypothesis stateful test).

The cell runs on the fakes with the hardwired chain bypassed (``bypass_chain``: the simulated PLC
grants laser enable on cellctl's permit and heartbeat alone), so that what is checked is cellctl's
own layer. The checks come from the fakes' ground truth, at every emission start (the fake laser
calls an observer from inside ``fire()``) and sampled while the beam is on (a checker thread):

- an emission starts only in Execute, with the robot still at a planned tile's pose, the door lock
  asked for and the permit on, and no interlock input broken for longer than ``stale_after``;
- while the beam is on, the state is Execute (or Holding / Stopping, which finish the tile), the
  robot does not move, and no input stays broken for longer than ``stale_after``;
- no tile is fired more often than once plus the refires an operator chose for it, and none is
  journaled done twice, within a job;
- every tile is planned (not yet run), done, in doubt or skipped whenever the machine rests, and
  at the end;
- no exception escapes: the sequencer and monitor threads live, no internal error was caught, no
  thread died with an exception.
"""

from __future__ import annotations

import functools
import shutil
import tempfile
import threading
import time
import traceback
from collections import Counter
from pathlib import Path

import pytest
from hypothesis import HealthCheck, settings
from hypothesis import strategies as st
from hypothesis.errors import Flaky
from hypothesis.stateful import (
    RuleBasedStateMachine,
    initialize,
    invariant,
    rule,
    run_state_machine_as_test,
)

from cellctl.core.errors import CellError
from cellctl.core.vocab import State
from cellctl.runtime.config import load_config
from cellctl.runtime.journal import TILE_STATES
from cellctl.runtime.supervisor import Supervisor
from cellctl.sim.cell import SimCell
from fakes.plans import nearest_tile, write_grid_plan

REPO = Path(__file__).resolve().parents[3]
OVERRIDES = ["camera.width=320", "camera.height=240", "sim.time_scale=0.005", "interlocks.rate=400",
             "devices.distance_sensors='none://'",
             "driver.enclosure.bypass_chain=true"]
COMMANDS = ["reset", "start", "stop", "hold", "unhold", "suspend", "unsuspend", "abort", "clear"]
FAULTS = ["door_open", "estop", "fume_fail", "air_low", "light_curtain", "key_off", "plc_link_down",
          "laser_fault", "laser_no_reply", "robot_protective_stop", "robot_link_down", "move_stall"]
EMITTING_STATES = (State.EXECUTE, State.HOLDING, State.STOPPING)
REST_STATES = (State.IDLE, State.STOPPED, State.HELD, State.SUSPENDED, State.ABORTED, State.COMPLETE)

FIRST_FAILURES: list[str] = []  # as first seen: a timing-dependent failure may not replay the same way


def recorded(fn):
    """Keep the first failure's traceback, so that when hypothesis cannot replay it (a thread's
    timing differs) the test still reports what broke rather than only that the replay was flaky."""

    @functools.wraps(fn)
    def wrapper(self, *args, **kwargs):
        try:
            return fn(self, *args, **kwargs)
        except Exception as exc:
            FIRST_FAILURES.append(f"{fn.__name__}: " + "".join(traceback.format_exception(exc)))
            raise

    return wrapper


class Checker:
    """Ground-truth watcher: an emission observer and a sampling thread."""

    def __init__(self, machine: "CellMachine"):
        self.m = machine
        world = machine.cell.world()
        self.world = world
        self.laser = world.devices["laser"]
        self.violations: list[str] = []
        self.keys: list[tuple[object, str | None, int | None]] = []  # (shot, job, seq)
        self.grace = machine.loaded.config.interlocks.stale_after
        self.tol = machine.loaded.config.limits.settle_tolerance * 2
        world.emission_observers.append(self.on_emission)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._sample, name="invariant-checker", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5)
        self.world.emission_observers.remove(self.on_emission)

    def violation(self, text: str) -> None:
        self.violations.append(text)

    def on_emission(self, shot) -> None:
        sup = self.m.cell.supervisor
        state = sup.machine.state  # exact: fire() runs under the machine's lock
        t = shot.truth
        job = sup.job
        seq = nearest_tile(job.plan, t["pose"], self.tol) if job is not None and job.plan is not None else None
        self.keys.append((shot, job.id if job else None, seq))
        if state != State.EXECUTE:
            self.violation(f"emission started in {state.label}")
        bad = t["inputs_bad_since"]
        if bad is not None and shot.start - bad > self.grace:
            self.violation(f"emission started {1000 * (shot.start - bad):.0f} ms after an interlock broke: {t['inputs']}")
        if t["robot_moving"]:
            self.violation("emission started with the robot moving")
        if seq is None:
            self.violation(f"emission started away from every planned tile: {t['pose']}")
        if not t["door_lock_requested"] or not t["permit"]:
            self.violation("emission started without the door lock asked for or without the permit")

    def _sample(self) -> None:
        while not self._stop.is_set():
            if self.laser.emitting():
                sup = self.m.cell.supervisor
                state = sup.machine.state
                truth = self.world.truth()
                now = time.monotonic()
                bad = truth["inputs_bad_since"]
                shot = self.laser.shots[-1] if self.laser.shots else None
                if self.laser.emitting():  # still: so the state seen is the state while emitting
                    if state not in EMITTING_STATES:
                        self.violation(f"emitting in {state.label}")
                    if bad is not None and now - bad > self.grace + 0.01:
                        self.violation(f"emitting {1000 * (now - bad):.0f} ms after an interlock broke: {truth['inputs']}")
                    if truth["robot_moving"]:
                        self.violation("emitting while the robot moves")
                    if shot is not None and shot.end is None and shot.pose is not None:
                        d = sum((a - b) ** 2 for a, b in zip(shot.pose[:3], truth["pose"][:3])) ** 0.5
                        if d > self.tol:
                            self.violation(f"the robot moved {d * 1000:.2f} mm during an emission")
            time.sleep(0.0005)


class CellMachine(RuleBasedStateMachine):
    plan_path: str = ""

    def __init__(self):
        super().__init__()
        self.dir = Path(tempfile.mkdtemp(prefix="cellctl-inv-"))
        self.loaded = load_config(REPO / "config" / "sim.toml", OVERRIDES)
        self.cell = SimCell(self.loaded, self.dir / "out")
        self.cell.__enter__()
        self.checker = Checker(self)
        self.refires: Counter = Counter()
        self.thread_errors: list[str] = []
        self._hook = threading.excepthook
        threading.excepthook = lambda args: self.thread_errors.append(f"{args.thread.name}: {args.exc_value!r}")
        self.steps = 0

    @property
    def sup(self) -> Supervisor:
        return self.cell.supervisor

    def _cmd(self, name: str, args: dict | None = None) -> dict:
        reply = self.sup.run_command(name, args or {}, operator="hypothesis")
        assert isinstance(reply, dict) and isinstance(reply.get("ok"), bool), reply
        return reply

    @initialize()
    @recorded
    def start_a_job(self):
        self._cmd("reset")
        assert self.sup.wait_until(lambda s: s == State.IDLE, 5)
        assert self._cmd("load", {"job": {"name": "invariants", "plan": self.plan_path}})["ok"]
        self._cmd("start")

    @rule(name=st.sampled_from(COMMANDS))
    @recorded
    def command(self, name):
        self._cmd(name)

    @rule()
    @recorded
    def load_again(self):
        self._cmd("load", {"job": {"name": "again", "plan": self.plan_path}})

    @rule(mode=st.sampled_from(["Production", "Manual"]))
    @recorded
    def mode(self, mode):
        self._cmd("mode", {"mode": mode})

    @rule(kind=st.sampled_from(FAULTS), duration=st.one_of(st.none(), st.floats(0.5, 30.0)),
          at=st.floats(0.0, 4.0))
    @recorded
    def inject(self, kind, duration, at):
        self.cell.world().inject(kind, at=at, duration=duration)

    @rule()
    @recorded
    def clear_faults(self):
        self.cell.world().clear()

    @rule(ms=st.integers(1, 40))
    @recorded
    def wait(self, ms):
        time.sleep(ms / 1000)

    @rule(decision=st.sampled_from(["skip", "refire"]))
    @recorded
    def decide(self, decision):
        job = self.sup.job
        if job is None:
            return
        doubt = [t.seq for t in self.cell.journal.tiles(job.id) if t.state == "in_doubt"]
        if not doubt:
            return
        if self._cmd("decide", {"tile": doubt[0], "decision": decision})["ok"] and decision == "refire":
            self.refires[(job.id, doubt[0])] += 1

    @rule(fix=st.booleans(), decision=st.sampled_from(["skip", "refire"]))
    @recorded
    def operator_recovers(self, fix, decision):
        """What an operator does to get going again from wherever the cell stands (after fixing the
        cause, or not): decide the tiles in doubt, then unsuspend / unhold / clear, reset, start."""
        if fix:
            self.cell.world().clear()
            time.sleep(0.01)
        job = self.sup.job
        if job is not None:
            for t in self.cell.journal.tiles(job.id):
                if t.state == "in_doubt" and self._cmd("decide", {"tile": t.seq, "decision": decision})["ok"] \
                        and decision == "refire":
                    self.refires[(job.id, t.seq)] += 1
        plan = {State.SUSPENDED: ["unsuspend"], State.HELD: ["unhold"], State.ABORTED: ["clear", "reset", "start"],
                State.STOPPED: ["reset", "start"], State.COMPLETE: ["reset", "start"], State.IDLE: ["start"]}
        for c in plan.get(self.sup.machine.state, []):
            if not self._cmd(c)["ok"]:
                break
            self.sup.wait_until(lambda s: s not in (State.CLEARING, State.RESETTING, State.STOPPING,
                                                    State.ABORTING), 2)

    @rule()
    @recorded
    def restart_daemon(self):
        """cellctl stopped and started again on the same journal and the same (living) devices."""
        old = self.sup
        old.shutdown("restart (test)")
        for attempt in range(2):
            sup = Supervisor(self.loaded, self.cell.journal, out_dir=self.cell.out_dir, flat_out=True,
                             clock=self.cell.parts.clock, shared=self.cell.parts.shared,
                             devices=old.devices)
            self.cell.supervisor = sup
            try:
                sup.start()
                return
            except CellError:  # a device it cannot reach: cellctl does not start; the operator fixes it
                assert attempt == 0
                assert not self.checker.laser.emitting()
                self.cell.world().clear()

    # --- invariants ----------------------------------------------------------------------------------
    @invariant()
    @recorded
    def nothing_unsafe_was_seen(self):
        assert self.checker.violations == [], self.checker.violations[:5]
        assert self.cell.world().observer_errors == []

    @invariant()
    @recorded
    def no_exception_escaped(self):
        sup = self.sup
        assert all(sup.threads_alive().values()), sup.threads_alive()
        assert sup.internal_errors == [], sup.internal_errors[:3]
        assert self.thread_errors == [], self.thread_errors

    @invariant()
    @recorded
    def no_tile_fired_twice_by_accident(self):
        shots: Counter = Counter()
        for _shot, job, seq in list(self.checker.keys):
            shots[(job, seq)] += 1
        for key, n in shots.items():
            assert n <= 1 + self.refires[key], f"tile {key} fired {n}x with {self.refires[key]} refire(s)"

    @invariant()
    @recorded
    def tiles_rest_in_a_resting_state(self):
        job = self.sup.job
        if job is None or job.plan is None:
            return
        tiles = self.cell.journal.tiles(job.id)
        assert all(t.state in TILE_STATES for t in tiles)
        state = self.sup.machine.state
        if state in REST_STATES and self.sup.machine.state == state:
            busy = [(t.seq, t.state) for t in tiles if t.state in ("moving", "settled", "firing")]
            if busy and self.sup.machine.state == state:
                time.sleep(0.05)  # a job thread may be a step behind the state it was told about
                tiles = self.cell.journal.tiles(job.id)
                busy = [(t.seq, t.state) for t in tiles if t.state in ("moving", "settled", "firing")]
                if self.sup.machine.state in REST_STATES:
                    assert busy == [], f"in {state.label}: {busy}"

    @recorded
    def teardown(self):
        try:
            self.cell.close()
        finally:
            threading.excepthook = self._hook
            self.checker.stop()
        from cellctl.runtime.journal import Journal

        j = Journal(self.dir / "out" / "journal.sqlite")
        try:
            done_twice = []
            for rec in j.jobs():
                for t in j.tiles(rec.id):
                    assert t.state in ("planned", "done", "in_doubt", "skipped"), (rec.id, t)
                done = Counter(e.data["seq"] for e in j.events(rec.id)
                               if e.kind == "tile" and e.data and e.data.get("state") == "done")
                done_twice += [(rec.id, seq) for seq, n in done.items() if n > 1]
            assert done_twice == [], f"journaled done twice: {done_twice}"
        finally:
            j.close()
        assert self.checker.violations == [], self.checker.violations[:5]
        shutil.rmtree(self.dir, ignore_errors=True)


def _run(tmp_path, examples: int, steps: int) -> None:
    CellMachine.plan_path = str(write_grid_plan(tmp_path / "grid.json", 2, 3))
    FIRST_FAILURES.clear()
    try:
        run_state_machine_as_test(CellMachine, settings=settings(
            max_examples=examples, stateful_step_count=steps, deadline=None, database=None,
            suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much]))
    except Flaky:
        if not FIRST_FAILURES:
            raise
        pytest.fail("an invariant broke, and hypothesis could not replay it; as first seen:\n"
                    + FIRST_FAILURES[0], pytrace=False)


CI_EXAMPLES, CI_BUDGET, CHUNK = 250, 20.0, 10  # as many as 20 s allow (about 100 on a quiet 2-core machine)


def test_safety_invariants(tmp_path, record_property):
    """CI: up to 250 examples of 40 steps, in chunks of 10 while the time budget (20 s) lasts, so that on a
    machine busy with other work (fewer examples then) it still ends well inside the case limit."""
    t0, done = time.monotonic(), 0
    while done < CI_EXAMPLES and (done == 0 or time.monotonic() - t0 < CI_BUDGET):
        _run(tmp_path, examples=CHUNK, steps=40)
        done += CHUNK
    record_property("examples", done)
    print(f"{done} examples in {time.monotonic() - t0:.0f} s")


@pytest.mark.nightly
@pytest.mark.timeout(3600)  # 2000 examples take far longer than the default case limit
def test_safety_invariants_nightly(tmp_path):
    _run(tmp_path, examples=2000, steps=60)
