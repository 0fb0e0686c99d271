"""The HMI server in this process, on a simulated cell, driven over real Zenoh sessions on loopback."""

import json
import queue
import threading
import time

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cellctl.core.vocab import State
from cellctl.runtime.hmi.client import Publications
from cellctl.runtime.hmi.keys import COMMANDS, CellKeys

K = CellKeys("sim-1")


def commands_in_journal(cell):
    return [e.data for e in cell.journal.events(None) if e.kind == "command"]


def test_status_and_commands_carry_the_operator_into_the_journal(hmi_cell, client):
    with hmi_cell() as (cell, server, ep), client(ep) as c:
        [status] = c.status("sim-1")
        assert status["ok"] and status["cell"] == "sim-1" and status["state"] == "Stopped"
        assert c.cells() == ["sim-1"]
        reply = c.command("sim-1", "reset", operator="anna")
        assert reply["ok"] and reply["cell"] == "sim-1" and reply["command"] == "reset"
        assert cell.wait(lambda s: s == State.IDLE, 5)
        refused = c.command("sim-1", "hold", operator="bo")
        assert refused == {"cell": "sim-1", "command": "hold", "ok": False, "error": "Hold refused: state is Idle", "code": "state",
                           "state": "Idle"}
        logged = commands_in_journal(cell)
        assert [(d["operator"], d["command"], d["ok"]) for d in logged] == [("anna", "reset", True), ("bo", "hold", False)]
        assert logged[1]["message"] == "Hold refused: state is Idle"


def test_state_and_mode_changes_are_published(hmi_cell, client):
    with hmi_cell() as (cell, server, ep), client(ep) as c:
        inbox = Publications()
        c.watch(inbox, "sim-1")
        inbox.wait(lambda k, m: k == "alive" and m == {"cell": "sim-1", "alive": True}, 5)
        c.command("sim-1", "reset", operator="anna")
        msg = inbox.wait(lambda k, m: k == "state" and m["state"] == "Idle", 5)
        assert msg["cell"] == "sim-1" and msg["previous"] == "Resetting" and msg["mode"] == "Production"
        assert abs(msg["ts"] - time.time()) < 5
        assert c.command("sim-1", "mode", {"mode": "maintenance"}, "anna")["ok"]
        msg = inbox.wait(lambda k, m: k == "state" and m["mode"] == "Maintenance", 5)
        assert msg["state"] == "Idle"
        event = inbox.wait(lambda k, m: k == "events" and m.get("command") == "mode")
        assert (event["operator"], event["message"]) == ("anna", "unit mode is Maintenance")


def test_a_job_driven_over_zenoh_publishes_plan_progress_and_journal(hmi_cell, client):
    with hmi_cell("plan.approval='operator'", "hmi.progress_rate=20", "sim.time_scale=0.002") as (cell, server, ep), \
            client(ep) as c:
        inbox = Publications()
        c.watch(inbox, "sim-1")
        assert c.command("sim-1", "reset", operator="anna")["ok"]
        assert cell.wait(lambda s: s == State.IDLE, 5)
        loaded = c.command("sim-1", "load", {"job": {"name": "panel"}}, "anna")
        assert loaded["ok"], loaded
        job = loaded["job"]
        assert c.command("sim-1", "start", operator="anna")["ok"]
        plan = inbox.wait(lambda k, m: k == "plan", 60)
        assert plan["job"] == job and plan["plan"]["schema"] == "cellctl.plan/2" and plan["files"]["picture"].endswith("plan.png")
        queried = c.request(K.plan)
        assert queried["ok"] and queried["approved"] is False and queried["plan"] == plan["plan"]
        assert c.get_bytes(K.plan_png)[:8] == b"\x89PNG\r\n\x1a\n"
        # waiting for approval is Execute: progress goes out at the configured rate
        inbox.drain()
        time.sleep(0.5)
        waiting = [m for k, m in inbox.drain() if k == "progress" and m.get("phase") == "approval"]
        assert 5 <= len(waiting) <= 15, len(waiting)
        assert c.command("sim-1", "approve", operator="anna")["ok"]
        inbox.wait(lambda k, m: k == "state" and m["state"] == "Complete", 60)
        total = plan["plan"]["tiles"]
        # publications on different keys may arrive in another order than they were sent
        inbox.wait(lambda k, m: k == "progress" and m.get("job") == job and m["tile"] == len(total), 10)
        inbox.drain()
        progress = [m for k, m in inbox.seen if k == "progress" and m.get("job") == job]
        tiles = [m["tile"] for m in progress]
        assert tiles == sorted(tiles) and tiles[-1] == len(total) > 0, "tile n of N, never backwards"
        assert {m["tiles"] for m in progress if m["phase"] == "tiles"} == {len(total)}
        jobs = c.request(K.journal)
        assert jobs["ok"] and jobs["jobs"][0]["id"] == job and jobs["jobs"][0]["status"] == "complete"
        history = c.request(K.journal_job(job))
        assert history["ok"] and history["tiles"] == {"done": len(total)} and history["in_doubt"] == []
        ops = [e["data"]["operator"] for e in history["events"] if e["kind"] == "command"]
        assert ops == ["anna", "anna", "anna"], "load, start and approve are on the job's record"
        page = c.request(K.journal_job(job) + "?limit=3")
        rest = c.request(K.journal_job(job) + f"?after={page['next_after']};limit=5000")
        assert [e["id"] for e in page["events"] + rest["events"]] == [e["id"] for e in history["events"]]
        assert c.request(K.journal_job("J-nope"))["error"] == "no job 'J-nope' in the journal"
        assert "must be an integer" in c.request(K.journal_job(job) + "?limit=lots")["error"]


def test_malformed_requests_get_a_readable_reply_and_run_nothing(hmi_cell, client):
    with hmi_cell("hmi.max_payload=4096") as (cell, server, ep), client(ep) as c:
        cases = [
            (K.cmd("reset"), b"reset now", "reset: payload is not JSON"),
            (K.cmd("start"), b'{"operator": 42}', "start: operator: must be a string, got 42"),
            (K.cmd("decide"), b'{"operator": "a", "tile": "x", "decision": "skip"}', "decide: tile: must be an integer"),
            (K.cmd("mode"), b'{"operator": "a", "mode": "manual", "sudo": true}', "mode: sudo: unknown key"),
            (K.cmd("abort"), None, "abort: empty payload"),
            (K.cmd("reset"), b'{"operator": "a", "pad": "' + b"x" * 5000 + b'"}',
             "reset: payload of 5028 bytes is over the limit of 4096 bytes"),
            (K.cmd("start"), b"x" * 1_000_000, "start: payload of 1000000 bytes is over the limit of 4096 bytes"),
            (K.cmd("selfdestruct"), b'{"operator": "a"}', "unknown command 'selfdestruct'"),
            (K.cmd("reset/now"), b'{"operator": "a"}', "unknown command 'reset/now'"),
        ]
        for key, payload, expected in cases:
            reply = c.request(key, payload)
            assert reply["ok"] is False and reply["error"].startswith(expected), (key, reply)
            assert reply["state"] == "Stopped"
        # a wildcard reaches every command queryable: one error reply, no command run
        replies = c.replies(K.cmd("*"), b'{"operator": "a"}')
        assert [r["error"] for r in replies] == [
            "cellctl/sim-1/cmd/*: commands go to one exact key, e.g. cellctl/sim-1/cmd/start; nothing was done"]
        everything = c.replies("cellctl/**", b'{"operator": "a"}')
        assert {r.get("_key") for r in everything} >= {K.status, K.plan, K.journal, K.schema}
        time.sleep(0.2)
        assert cell.supervisor.machine.state == State.STOPPED
        assert commands_in_journal(cell) == [], "nothing malformed reached the supervisor"
        assert server.health() == "" and c.status("sim-1")[0]["ok"]


def test_schema_queryable_serves_every_command(hmi_cell, client):
    with hmi_cell() as (cell, server, ep), client(ep) as c:
        reply = c.request(K.schema)
        assert reply["ok"] and set(reply["commands"]) == set(COMMANDS) and reply["max_payload"] == 65536


def test_fuzzed_payloads_never_stop_the_server(hmi_cell, client):
    names = st.one_of(st.sampled_from(COMMANDS), st.text(alphabet="abcxyz_-0123", min_size=1, max_size=12))
    json_values = st.recursive(st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False) | st.text(max_size=20),
                               lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4),
                               max_leaves=12)
    bodies = st.one_of(
        st.binary(max_size=300),
        json_values.map(lambda v: json.dumps(v).encode()),
        st.dictionaries(st.sampled_from(["operator", "job", "tile", "decision", "mode", "reason", "x"]), json_values,
                        max_size=4).map(lambda d: json.dumps(d).encode()),
    )
    with hmi_cell() as (cell, server, ep), client(ep) as c:
        answered = []

        @settings(max_examples=150, deadline=None, database=None,
                  suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
        @given(name=names, body=bodies)
        def one(name, body):
            replies = c.replies(K.cmd(name), body or None)
            assert len(replies) == 1, (name, body, replies)
            reply = replies[0]
            assert isinstance(reply["ok"], bool)
            if not reply["ok"]:
                assert isinstance(reply["error"], str) and reply["error"]
            answered.append(reply)

        one()
        assert len(answered) >= 100
        assert server.health() == "" and all(t.is_alive() for t in threading.enumerate() if t.name.startswith("hmi-"))
        assert c.status("sim-1")[0]["ok"]
        cell.supervisor.run_command("abort", {}, "test")  # whatever the fuzz started, stop it


def test_closing_the_server_takes_the_cell_off_the_network(hmi_cell, client):
    with hmi_cell() as (cell, server, ep), client(ep) as c:
        inbox = Publications()
        c.watch(inbox, "sim-1")
        inbox.wait(lambda k, m: k == "alive" and m["alive"], 5)
        server.stop_commands()
        assert c.command("sim-1", "reset", operator="anna")["error"] == "reset refused: cellctl is shutting down"
        server.close()
        inbox.wait(lambda k, m: k == "alive" and m == {"cell": "sim-1", "alive": False}, 5)
        assert cell.supervisor.machine.state == State.STOPPED


def test_a_flood_gets_busy_replies_at_once_and_the_worker_goes_on(sim_cell, free_port, client):
    from cellctl.runtime.hmi.server import HmiServer
    from cellctl.runtime.hmi.zconfig import daemon_config

    ep = f"tcp/127.0.0.1:{free_port()}"
    with sim_cell(f"hmi.listen=['{ep}']") as cell:
        release = threading.Event()
        real_status = cell.supervisor.status
        cell.supervisor.status = lambda: (release.wait(10), real_status())[1]  # a slow request
        server = HmiServer(cell.supervisor, daemon_config(cell.loaded)[0], max_queued=2)
        server.start()
        try:
            with client(ep) as c:
                replies: queue.Queue = queue.Queue()
                for _ in range(6):
                    c.session.get(K.status, lambda r: replies.put(r), timeout=10)
                early = [replies.get(timeout=5) for _ in range(3)]  # while the worker is held up
                assert all(r.err is not None and b"cell busy" in r.err.payload.to_bytes() for r in early)
                release.set()
                rest = [replies.get(timeout=10) for _ in range(3)]
                answered = [r for r in early + rest if r.ok is not None]
                assert 2 <= len(answered) <= 3, "the queue's 2, and the one held up if it was taken yet"
                assert c.status("sim-1")[0]["ok"]
                assert server.health() == ""
        finally:
            release.set()
            server.close()


def test_an_oversized_command_gets_a_refusal_and_the_limits_agree(hmi_cell, client, capsys):
    """Issue 12, item 16: a payload of 1 MiB or more used to get no reply at all."""
    import pytest

    from cellctl.cli import main
    from cellctl.runtime.hmi.client import NoReply

    with hmi_cell() as (cell, server, ep), client(ep) as c:
        schema = c.request(K.schema)
        assert (schema["max_payload"], schema["max_message"]) == (65536, 1 << 20), "what the cell says it takes"
        pad = b'{"operator": "a", "pad": "%s"}'
        # over max_payload but within the transport's limit: the cell's own refusal
        reply = c.request(K.cmd("load"), pad % (b"x" * 500_000))
        assert reply["error"] == "load: payload of 500028 bytes is over the limit of 65536 bytes"
        # over the transport's limit the query never reaches the cell: Zenoh drops it, no reply at all
        huge = pad % (b"x" * schema["max_message"])
        assert c.replies(K.cmd("load"), huge, timeout=1.0) == []
        with pytest.raises(NoReply, match="over what the cell's transport takes in one message"):
            c.request(K.cmd("load"), huge, timeout=1.0)
        # so the client checks the size first: refused at once, unsent, in the cell's words
        t0 = time.monotonic()
        args = {"job": {"name": "x" * 2_000_000}}
        size = len(json.dumps({**args, "operator": "anna"}).encode())
        reply = c.command("sim-1", "load", args, operator="anna")
        assert time.monotonic() - t0 < 1.0
        assert reply == {"cell": "sim-1", "command": "load", "ok": False, "sent": False,
                         "error": f"load: payload of {size} bytes is over the limit of 65536 bytes "
                                  "(the cell's hmi.max_payload); not sent"}
        capsys.readouterr()
        assert main(["ctl", "--connect", ep, "--operator", "anna", "--json", json.dumps(args), "load"]) == 1
        out = capsys.readouterr().out
        assert f'"error": "load: payload of {size} bytes is over the limit of 65536 bytes' in out
        # small commands need no size check, and the link took no harm
        assert c.command("sim-1", "reset", operator="anna")["ok"]
        assert [d["command"] for d in commands_in_journal(cell)] == ["reset"]


def test_refused_requests_are_counted_and_logged_a_few_times_a_minute(hmi_cell, client):
    """Issue 12, item 17: each refused payload wrote one warning, without a limit."""
    from structlog.testing import capture_logs

    from cellctl.runtime.hmi.server import REFUSALS_LOGGED

    with hmi_cell() as (cell, server, ep), client(ep) as c, capture_logs() as logs:
        n = 3 * REFUSALS_LOGGED
        for i in range(n):
            payload = b"not json %d" % i if i % 3 else b'{"operator": "a", "pad": "' + b"x" * 70_000 + b'"}'
            assert c.request(K.cmd("start"), payload)["ok"] is False
        assert c.request(K.cmd("launch"), b'{"operator": "a"}')["error"].startswith("unknown command 'launch'")
        status = c.status("sim-1")[0]
        assert status["hmi"] == {"refused": n + 1, "publications_dropped": 0}
        lines = [e for e in logs if e["event"] == "HMI command refused"]
        assert len(lines) == REFUSALS_LOGGED, f"{len(lines)} lines for {n + 1} refusals"
        assert lines[0]["error"].startswith("start: payload of 70028 bytes is over the limit")
        assert server.refusals.total == n + 1
