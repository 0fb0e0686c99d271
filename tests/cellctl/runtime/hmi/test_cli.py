"""`cellctl ctl` and `cellctl status` against a cell served in this process."""

import json
import threading
import time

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


def test_ctl_and_status_with_no_daemon_answer_at_once_in_one_line(free_port, capsys):
    """No `cellctl run`: within about 2 s, one line naming the cell and the endpoint, and no
    Zenoh internals (it used to wait 6 s and print a Rust source path)."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    for argv, who in ((["ctl", "--connect", ep, "--cell", "sim-1", "reset"], "cell sim-1"),
                      (["status", "--connect", ep], "the cell network")):
        t0 = time.monotonic()
        assert main(argv) == 2
        took = time.monotonic() - t0
        err = capsys.readouterr().err.strip().splitlines()
        assert err == [f"cellctl: error: cannot reach {who} at {ep}: nothing answered; is `cellctl run` running?"]
        assert took < 2.0, f"{argv[0]} took {took:.1f} s"


def test_cellctl_status_as_a_process_with_no_daemon(free_port):
    import subprocess
    import sys

    ep = f"tcp/127.0.0.1:{free_port()}"
    p = subprocess.run([sys.executable, "-m", "cellctl", "status", "--connect", ep, "--cell", "bay3-cell1"],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and p.stdout == ""
    assert p.stderr.splitlines() == [
        f"cellctl: error: cannot reach cell bay3-cell1 at {ep}: nothing answered; is `cellctl run` running?"]
    assert ".rs" not in p.stderr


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
