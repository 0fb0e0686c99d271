import pytest

from cellctl.core.errors import CommandRefused
from cellctl.core.vocab import Command, Mode, State
from cellctl.runtime.machine import ACTING_STATES, COMMANDS, STATE_COMPLETE, PackMLMachine, mermaid, next_state, transition_table

LEGAL = {(state, cmd) for cmd, (sources, _) in COMMANDS.items() for state in sources}


def machine_in(state: State) -> PackMLMachine:
    return PackMLMachine(initial=state)


@pytest.mark.parametrize("state", list(State))
@pytest.mark.parametrize("cmd", list(Command))
def test_every_command_in_every_state(state, cmd):
    m = machine_in(state)
    if (state, cmd) in LEGAL:
        assert m.command(cmd) == COMMANDS[cmd][1]
    else:
        with pytest.raises(CommandRefused) as err:
            m.command(cmd)
        assert str(err.value) == f"{cmd.label} refused: state is {state.label}"
        assert m.state == state


def test_packml_numbers_and_targets():
    assert State.EXECUTE == 6 and State.HELD == 11 and State.COMPLETE == 17
    assert Command.CLEAR == 9 and Mode.MANUAL == 3
    assert next_state(State.IDLE, Command.START) == State.STARTING
    assert next_state(State.HELD, Command.START) is None
    assert next_state(State.ABORTED, Command.STOP) is None  # Aborted needs Clear
    assert next_state(State.CLEARING, Command.ABORT) == State.ABORTING


@pytest.mark.parametrize("state", sorted(STATE_COMPLETE))
def test_state_complete_leads_on(state):
    m = machine_in(state)
    assert m.state_complete(state)
    assert m.state == STATE_COMPLETE[state]


@pytest.mark.parametrize("state", sorted(set(State) - set(STATE_COMPLETE)))
def test_wait_states_do_not_complete(state):
    m = machine_in(state)
    assert not m.state_complete()
    assert m.state == state


def test_state_complete_checks_expected_state():
    m = machine_in(State.HOLDING)
    assert not m.state_complete(State.SUSPENDING)
    assert m.state == State.HOLDING


def test_acting_states_are_exactly_the_completing_ones():
    assert State.EXECUTE not in ACTING_STATES
    assert ACTING_STATES == frozenset(STATE_COMPLETE) - {State.EXECUTE}


def test_happy_path_and_listeners():
    m = PackMLMachine()
    seen = []
    m.add_listener(lambda a, b, cause: seen.append((a, b)))
    m.command(Command.RESET)
    m.state_complete()
    m.command(Command.START)
    m.state_complete()
    m.command(Command.HOLD)
    m.state_complete()
    m.command(Command.UNHOLD)
    m.state_complete()
    m.state_complete()  # Execute -> Completing
    m.state_complete()
    assert m.state == State.COMPLETE
    assert seen[0] == (State.STOPPED, State.RESETTING)
    assert (State.HELD, State.UNHOLDING) in seen


def test_mode_changes_only_where_nothing_moves():
    m = machine_in(State.IDLE)
    m.set_mode(Mode.MAINTENANCE)
    assert m.mode == Mode.MAINTENANCE
    m2 = machine_in(State.EXECUTE)
    with pytest.raises(CommandRefused, match="state is Execute"):
        m2.set_mode(Mode.MANUAL)


def test_table_is_data_and_diagram_draws_it(repo_root):
    rows = transition_table()
    assert ("start", "Idle", "Starting") in rows
    assert ("state_complete", "Execute", "Completing") in rows
    assert len(rows) == len(LEGAL) + len(STATE_COMPLETE)
    text = mermaid()
    for s in State:
        assert s.label in text
    doc = (repo_root / "docs" / "state-machine.md").read_text()
    assert mermaid().split("stateDiagram-v2", 1)[1].strip()[:200] in doc, "docs/state-machine.md is out of date"
