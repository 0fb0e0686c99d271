"""The PackML (ISA-TR88.00.02) state model, with the transition table as plain data.

Acting states (Starting, Holding, ...) end with ``state_complete()``, called by whoever finished
the acting work; wait states change only on a command. The table is data so that it can be
read, tested and drawn on its own, and the ``transitions`` library enforces it at run time.
"""

from __future__ import annotations

import threading
from collections.abc import Callable

from transitions import MachineError
from transitions.extensions import LockedMachine

from cellctl.core.errors import CommandRefused
from cellctl.core.vocab import Command, Mode, Refusal, State

S = State

# acting state -> the state its completion leads to (Execute completes into Completing)
STATE_COMPLETE: dict[State, State] = {
    S.STARTING: S.EXECUTE,
    S.EXECUTE: S.COMPLETING,
    S.COMPLETING: S.COMPLETE,
    S.RESETTING: S.IDLE,
    S.HOLDING: S.HELD,
    S.UNHOLDING: S.EXECUTE,
    S.SUSPENDING: S.SUSPENDED,
    S.UNSUSPENDING: S.EXECUTE,
    S.STOPPING: S.STOPPED,
    S.ABORTING: S.ABORTED,
    S.CLEARING: S.STOPPED,
}

ACTING_STATES: frozenset[State] = frozenset(STATE_COMPLETE) - {S.EXECUTE}
WAIT_STATES: frozenset[State] = frozenset(State) - ACTING_STATES - {S.EXECUTE}

_STOPPABLE = frozenset(State) - {S.STOPPED, S.STOPPING, S.ABORTING, S.ABORTED, S.CLEARING}
_ABORTABLE = frozenset(State) - {S.ABORTING, S.ABORTED}

# command -> (the states it is accepted in, the state it leads to)
COMMANDS: dict[Command, tuple[frozenset[State], State]] = {
    Command.RESET: (frozenset({S.STOPPED, S.COMPLETE}), S.RESETTING),
    Command.START: (frozenset({S.IDLE}), S.STARTING),
    Command.STOP: (_STOPPABLE, S.STOPPING),
    Command.HOLD: (frozenset({S.EXECUTE}), S.HOLDING),
    Command.UNHOLD: (frozenset({S.HELD}), S.UNHOLDING),
    Command.SUSPEND: (frozenset({S.EXECUTE}), S.SUSPENDING),
    Command.UNSUSPEND: (frozenset({S.SUSPENDED}), S.UNSUSPENDING),
    Command.ABORT: (_ABORTABLE, S.ABORTING),
    Command.CLEAR: (frozenset({S.ABORTED}), S.CLEARING),
}

# unit modes may change only where nothing is moving
MODE_CHANGE_STATES: frozenset[State] = frozenset({S.STOPPED, S.IDLE, S.ABORTED, S.COMPLETE})


def next_state(state: State, command: Command) -> State | None:
    """Where ``command`` leads from ``state``, or None when PackML does not allow it."""
    sources, dest = COMMANDS[command]
    return dest if state in sources else None


def transition_table() -> list[tuple[str, str, str]]:
    """(trigger, source, dest) rows, commands first, then state completions."""
    rows = [(c.name.lower(), s.label, d.label) for c, (srcs, d) in COMMANDS.items() for s in sorted(srcs)]
    rows += [("state_complete", s.label, d.label) for s, d in STATE_COMPLETE.items()]
    return rows


def _transitions_for_library() -> list[dict]:
    # triggers carry a prefix so they never shadow PackMLMachine's own methods
    return [{"trigger": f"_on_{t}", "source": s, "dest": d} for t, s, d in transition_table()]


Listener = Callable[[State, State, str], None]


class PackMLMachine:
    """Thread-safe PackML state machine with listeners called after every change."""

    def __init__(self, initial: State = S.STOPPED):
        self._lock = threading.RLock()
        self._listeners: list[Listener] = []
        self.mode = Mode.PRODUCTION
        self._machine = LockedMachine(
            model=self,
            states=[s.label for s in State],
            transitions=_transitions_for_library(),
            initial=initial.label,
            auto_transitions=False,
            ignore_invalid_triggers=False,
            model_attribute="_label",
            after_state_change=None,
        )
        self._changed = threading.Condition(self._lock)

    @property
    def state(self) -> State:
        return State[self._label.upper()]  # type: ignore[attr-defined]

    @property
    def lock(self) -> threading.RLock:
        """Held by every transition: hold it to act on the current state before anyone changes it
        (the supervisor starts emission under it, so emission starts only in Execute)."""
        return self._lock

    def add_listener(self, listener: Listener) -> None:
        self._listeners.append(listener)

    def command(self, command: Command) -> State:
        """Apply an operator command or raise CommandRefused naming the state."""
        with self._lock:
            before = self.state
            if next_state(before, command) is None:
                raise CommandRefused(f"{command.label} refused: state is {before.label}")
            self._fire(f"_on_{command.name.lower()}", before, command.label)
            return self.state

    def state_complete(self, expected: State | None = None) -> bool:
        """Finish the current acting state; with ``expected``, only if still in it."""
        with self._lock:
            before = self.state
            if expected is not None and before != expected:
                return False
            if before not in STATE_COMPLETE:
                return False
            self._fire("_on_state_complete", before, "state complete")
            return True

    def set_mode(self, mode: Mode) -> None:
        with self._lock:
            if self.state not in MODE_CHANGE_STATES:
                raise CommandRefused(f"mode change refused: state is {self.state.label}", Refusal.STATE)
            self.mode = mode

    def wake(self) -> None:
        """Have every ``wait_for`` look at its predicate again (a shutdown, say)."""
        with self._lock:
            self._changed.notify_all()

    def wait_for(self, predicate: Callable[[State], bool], timeout: float | None = None) -> bool:
        with self._lock:
            return self._changed.wait_for(lambda: predicate(self.state), timeout)

    def _fire(self, trigger: str, before: State, cause: str) -> None:
        try:
            getattr(self, trigger)()
        except MachineError as exc:  # the table above and the library disagree: a bug
            raise CommandRefused(f"{cause} refused: state is {before.label} ({exc.value})") from None
        after = self.state
        self._changed.notify_all()
        for listener in list(self._listeners):
            listener(before, after, cause)


def mermaid() -> str:
    """The state diagram as mermaid text, drawn by the transitions library from the same table."""
    from transitions.extensions import GraphMachine

    class _Model:
        pass

    model = _Model()
    GraphMachine(
        model=model,
        states=[s.label for s in State],
        transitions=_transitions_for_library(),
        initial=S.STOPPED.label,
        auto_transitions=False,
        graph_engine="mermaid",
        title="cellctl PackML state model",
    )
    return model.get_graph().draw(None)  # type: ignore[attr-defined]
