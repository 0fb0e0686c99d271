"""`cellctl ctl` and `cellctl status` against a cell served in this process."""

import json
import threading

from cellctl.cli import main
from cellctl.core.vocab import State


def printed(capsys):
    """The JSON document the command printed (the in-process server's log lines share stdout)."""
    out = "\n" + capsys.readouterr().out
    start = max(out.rfind("\n{\n"), out.rfind("\n[\n")) + 1
    return json.JSONDecoder().raw_decode(out[start:])[0]


def test_ctl_prints_the_reply_and_exits_nonzero_on_refusal(hmi_cell, capsys):
    with hmi_cell() as (cell, server, ep):
        base = ["ctl", "--connect", ep, "--operator", "anna"]
        assert main([*base, "reset"]) == 0, "the one cell on the network needs no --cell"
        reply = printed(capsys)
        assert reply["ok"] and reply["cell"] == "sim-1" and reply["command"] == "reset"
        assert cell.wait(lambda s: s == State.IDLE, 5)
        assert main([*base, "--cell", "sim-1", "hold"]) == 1
        assert printed(capsys)["error"] == "Hold refused: state is Idle"
        assert main([*base, "mode", "mode=maintenance"]) == 0
        assert cell.supervisor.machine.mode.label == "Maintenance"
        assert main([*base, "load", "name=door panel", "captures=['nowhere']"]) == 1
        assert printed(capsys)["error"] == "Load refused: capture 'nowhere' does not exist"
        assert main([*base, "--json", '{"tile": 3, "decision": "skip"}', "decide"]) == 1
        assert printed(capsys)["error"] == "decide refused: no job loaded"
        assert main([*base, "decide", "tile=three", "decision=skip"]) == 1
        assert printed(capsys)["error"] == "decide: tile: must be an integer, got 'three'"
        ops = [(e.data["operator"], e.data["command"]) for e in cell.journal.events(None) if e.kind == "command"]
        assert ops == [("anna", c) for c in ("reset", "hold", "mode", "load", "decide")]
        assert main([*base, "decide", "tile"]) == 2
        assert "argument 'tile': expected KEY=VALUE, e.g. tile=12 decision=skip" in capsys.readouterr().err
        assert main([*base, "--cell", "sim-9", "--timeout", "0.5", "reset"]) == 2
        assert "no reply from cellctl/sim-9/cmd/reset" in capsys.readouterr().err


def test_ctl_with_nothing_listening_fails_in_one_line(free_port, capsys):
    assert main(["ctl", "--connect", f"tcp/127.0.0.1:{free_port()}", "--timeout", "0.5", "reset"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("cellctl: error: cannot reach the cell network at tcp/127.0.0.1:")


def test_status_and_watch(hmi_cell, capsys):
    with hmi_cell() as (cell, server, ep):
        assert main(["status", "--connect", ep, "--cell", "sim-1"]) == 0
        status = printed(capsys)
        assert status["cell"] == "sim-1" and status["state"] == "Stopped"
        assert main(["status", "--connect", ep]) == 0
        assert [s["cell"] for s in printed(capsys)] == ["sim-1"]

        def later():
            cell.supervisor.machine.wait_for(lambda s: False, 0.3)
            cell.supervisor.run_command("reset", {}, "bo")

        t = threading.Thread(target=later)
        t.start()
        code = main(["status", "--connect", ep, "--cell", "sim-1", "--watch", "--count", "3"])
        t.join()
        assert code == 0
        lines = [json.loads(line) for line in capsys.readouterr().out.splitlines() if line.startswith('{"kind"')]
        assert lines[0]["kind"] == "status"
        kinds = {(m["kind"], m.get("state") or m.get("command") or m.get("alive")) for m in lines[1:]}
        assert ("alive", True) in kinds and len(lines) == 4
