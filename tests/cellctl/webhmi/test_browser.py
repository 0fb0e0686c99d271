"""The operator's screen in a real browser, against simulated cell daemons (separate processes):
a whole job driven from the page, through a daemon killed mid-tile and an in-doubt tile decided on
the plan; two locked-down cells on one page, where a read-only principal sees everything and has
its commands refused with the reason on the page."""

from __future__ import annotations

import json
import os
import sqlite3
import time
from pathlib import Path

import pytest

from cellctl.runtime.journal import verify_journal

CONFIG = Path(__file__).resolve().parents[3] / "config"
WAIT = 60_000  # ms


def _firing(journal: Path) -> int | None:
    """The tile the journal has as firing now, or None (read beside the daemon, as any reader may)."""
    try:
        db = sqlite3.connect(f"file:{journal}?mode=ro", uri=True, timeout=1)
        try:
            row = db.execute("SELECT seq FROM tiles WHERE state='firing'").fetchone()
        finally:
            db.close()
    except sqlite3.Error:
        return None
    return row[0] if row else None


def _kill_mid_tile(daemon, timeout: float = 60.0) -> int:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        seq = _firing(daemon.journal)
        if seq is not None:
            daemon.kill()
            return seq
        time.sleep(0.003)
    raise AssertionError("no tile was seen firing")


@pytest.mark.timeout(600)  # a whole job and a daemon restart, in a browser, on a busy machine
def test_a_job_from_the_page_through_a_crash_and_an_in_doubt_tile(daemons, hmi, browser, tmp_path):
    cell = daemons("cell")
    cell.wait_ready()
    screen = hmi("--connect", cell.endpoint)
    page = browser.new_page(viewport={"width": 1440, "height": 1000})
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    card = '[data-cell="sim-1"]'

    page.goto(screen.url)
    page.wait_for_selector(f'{card} .state[data-state="Stopped"]', timeout=WAIT)
    page.wait_for_selector(f'{card} .chip[data-input="door_closed"][data-ok="true"]', timeout=WAIT)
    page.click(f'{card} button[data-command="reset"]')  # not logged in: refused on the page
    page.wait_for_selector(f'{card} .controls > .answer[data-ok="false"]')
    assert "log in first" in page.inner_text(f"{card} .controls > .answer")

    page.fill("#login-name", "anna")
    page.click("#login-button")
    page.wait_for_selector("#logout-button:not([hidden])")
    page.click(f'{card} button[data-command="hold"]')  # the cell's own refusal, shown as it gave it
    page.wait_for_selector(f'{card} .controls > .answer[data-command="hold"][data-ok="false"]')
    assert page.inner_text(f"{card} .controls > .answer") == "Refused: Hold refused: state is Stopped"
    page.click(f'{card} button[data-command="reset"]')
    page.wait_for_selector(f'{card} .state[data-state="Idle"]', timeout=WAIT)

    page.click(f"{card} details.load summary")
    page.fill(f'{card} input[name="jobname"]', "left door")
    page.fill(f'{card} input[name="work_order"]', "WO-4711")
    page.fill(f'{card} input[name="part_serial"]', "SN-0042")
    page.click(f'{card} button[data-command="load"]')
    page.wait_for_selector(f"{card} .work-order", timeout=WAIT)
    assert page.inner_text(f"{card} .part-serial") == "SN-0042"
    page.click(f'{card} button[data-command="start"]')
    page.wait_for_selector(f'{card} .state[data-state="Execute"]', timeout=WAIT)
    page.wait_for_selector(f"{card} .approval:not([hidden])", timeout=120_000)
    page.wait_for_selector(f"{card} g.tile", timeout=WAIT)
    tiles = page.locator(f"{card} g.tile").count()
    assert tiles > 4
    assert page.locator(f'{card} g.tile[data-state="planned"]').count() == tiles
    page.click(f'{card} button[data-command="approve"]')
    page.wait_for_selector(f"{card} .approval", state="hidden", timeout=WAIT)
    page.wait_for_function(f"document.querySelectorAll('{card} g.tile.state-done').length >= 2", timeout=WAIT)

    seq = _kill_mid_tile(cell)
    page.wait_for_selector(f"{card} .alive:not(.yes)", timeout=WAIT)
    cell.start()
    cell.wait_ready()
    page.wait_for_selector(f"{card} .alive.yes", timeout=WAIT)
    doubt = f'{card} g.tile[data-seq="{seq}"].state-in_doubt'
    page.wait_for_selector(doubt, timeout=WAIT)
    page.wait_for_selector(f'{card} .decisions:not([hidden]) [data-seq="{seq}"]')
    page.click(f'{card} button[data-command="reset"]')
    page.wait_for_selector(f'{card} .state[data-state="Idle"]', timeout=WAIT)
    page.click(f'{card} button[data-command="start"]')
    page.wait_for_function(f"document.querySelector('{card} .phase').textContent.includes('decisions')", timeout=WAIT)
    page.click(doubt)  # the in-doubt tile on the plan: the operator decides
    page.wait_for_selector("#popover:not([hidden])")
    assert "is in doubt" in page.inner_text("#popover")
    if os.environ.get("CELLCTL_HMI_SCREENSHOT"):  # docs/hmi-screen.png: the moment an operator decides
        page.screenshot(path=os.environ["CELLCTL_HMI_SCREENSHOT"])
    page.click('#popover button[data-decide="refire"]')
    page.wait_for_selector(f'{card} .state[data-state="Complete"]', timeout=120_000)
    page.wait_for_function(f"document.querySelectorAll('{card} g.tile.state-done').length === {tiles}", timeout=WAIT)
    assert page.locator(f"{card} .decisions").is_hidden()
    assert f"tile {tiles} of {tiles}" in page.inner_text(f"{card} .ptext")

    # the history on the page: the job, its decision
    page.click(f"{card} details.journal summary")
    page.wait_for_selector(f"{card} .jobs tr[data-job]", timeout=WAIT)
    job = page.get_attribute(f"{card} .jobs tr[data-job]", "data-job")
    page.click(f'{card} .jobs tr[data-job="{job}"] button:text("history")')
    page.wait_for_selector(f"{card} .history table tr >> nth=3", timeout=WAIT)
    history = page.inner_text(f"{card} .history")
    assert "operator chose refire" in history and "WO-4711" in history
    # fields a later cell adds to its progress or plan are drawn as they come (injected here: the
    # simulated cell has no layers or inspection yet)
    page.evaluate("""() => {
        const c = window.cellctlHmi.cells['sim-1'];
        window.cellctlHmi.apply({cell: 'sim-1', set: {progress: {...c.progress, layer: 2, layers: 3,
            inspection: {remaining_paint: 0.12, rework_tiles: ['r01c02']}}}});
        const view = {...c.plan.view, keepouts: [{id: 'fastener row', reason: 'titanium', poly: [[-10, -10], [10, -10], [10, 10]]}],
                      rejected: [{id: 'r09c09', reason: 'unreachable', at: [0, 0]}]};
        window.cellctlHmi.apply({cell: 'sim-1', set: {plan: {...c.plan, view}}});
    }""")
    page.wait_for_selector(f'{card} polygon.keepout[data-keepout="fastener row"]')
    page.wait_for_selector(f'{card} g.rejected-marker[data-tile="r09c09"]')
    extras = page.inner_text(f"{card} .extras")
    assert "layer" in extras and "remaining paint" in extras and "r01c02" in extras
    page.hover(f'{card} g.tile[data-seq="{seq}"]')
    page.wait_for_selector("#tooltip:not([hidden])")
    assert f"#{seq} " in page.inner_text("#tooltip") and "state: done" in page.inner_text("#tooltip")
    assert errors == []

    # the part's record, written by the daemon at the job's end, and the journal's chain
    record_file = cell.state_dir / "jobs" / job / f"{job}.record.json"
    deadline = time.monotonic() + 30
    while not record_file.exists() and time.monotonic() < deadline:
        time.sleep(0.1)
    record = json.loads(record_file.read_text())
    assert record["job"]["work_order"] == "WO-4711" and record["operators"] == ["anna"]
    assert record["decisions"] == [{"ts": record["decisions"][0]["ts"], "operator": "anna", "tile": seq,
                                    "decision": "refire"}]
    [tile] = [t for t in record["tiles"] if t["seq"] == seq]
    assert tile["state"] == "done" and tile["fired"] == 2 and tile["decisions"][0]["decision"] == "refire"
    assert len(record["software"]) == 2, "both daemon starts are named"
    assert cell.stop() == 0
    v = verify_journal(cell.journal)
    assert v.ok, v.problem
    assert record["chain"]["head_entry"] <= v.head[0], "the record's head is in the verified chain"


USERS = {"hmi-1": "hmi-secret", "monitor-1": "monitor-secret"}


def _locked_down(tmp_path: Path) -> Path:
    """The example cell's access control and a password dictionary, over plain tcp on loopback."""
    import zenoh

    users = tmp_path / "zenoh-users.txt"
    users.write_text("".join(f"{u}:{p}\n" for u, p in USERS.items()))
    acl = json.loads(zenoh.Config.from_file(str(CONFIG / "zenoh-cell.example.json5")).get_json("access_control"))
    path = tmp_path / "zenoh-cell.json5"
    path.write_text(json.dumps({"mode": "peer", "scouting": {"multicast": {"enabled": False}},
                                "transport": {"auth": {"usrpwd": {"dictionary_file": str(users)}}},
                                "access_control": acl}))
    return path


@pytest.mark.timeout(600)  # a whole job and a daemon restart, in a browser, on a busy machine
def test_two_locked_down_cells_on_one_page_and_a_read_only_principal(daemons, hmi, browser, tmp_path):
    zconf = _locked_down(tmp_path)
    # the access control list and the passwords apply as on a locked-down cell; the links are tcp, not
    # tls (no certificates for a browser test), so the daemon's own lock-down check
    # (hmi.require_access_control, which asks for encrypted links) is left off here and tested in
    # tests/cellctl/runtime/hmi
    locked = [f"hmi.zenoh_config='{zconf}'"]
    a = daemons("cell-a", "cell.id='cell-a'", *locked)
    b = daemons("cell-b", "cell.id='cell-b'", *locked)
    a.wait_ready()
    b.wait_ready()
    # the HMI's own session reads as the monitoring principal; it reaches both cells as a peer
    client = tmp_path / "zenoh-hmi.json5"
    client.write_text(json.dumps({"mode": "peer", "listen": {"endpoints": []}, "scouting": {"multicast": {"enabled": False}},
                                  "connect": {"endpoints": [a.endpoint, b.endpoint]},
                                  "transport": {"auth": {"usrpwd": {"user": "monitor-1", "password": USERS["monitor-1"]}}}}))
    screen = hmi("--zenoh-config", str(client), "--timeout", "2")
    page = browser.new_page(viewport={"width": 1600, "height": 1000})
    page.goto(screen.url)
    for cell in ("cell-a", "cell-b"):
        page.wait_for_selector(f'[data-cell="{cell}"] .state[data-state="Stopped"]', timeout=WAIT)
        page.wait_for_selector(f'[data-cell="{cell}"] .chip[data-input="estop_ok"][data-ok="true"]', timeout=WAIT)
    assert page.locator("section.cell").count() == 2
    assert page.is_visible("#login-password"), "the cell network wants a password: the page asks for it"

    page.fill("#login-name", "monitor-1")  # a read-only principal logs in: it sees everything ...
    page.fill("#login-password", "wrong")
    page.click("#login-button")
    page.wait_for_function("document.getElementById('login-answer').textContent.includes('login refused')", timeout=WAIT)
    page.fill("#login-name", "monitor-1")
    page.fill("#login-password", USERS["monitor-1"])
    page.click("#login-button")
    page.wait_for_selector("#logout-button:not([hidden])", timeout=WAIT)
    page.click('[data-cell="cell-b"] button[data-command="reset"]')  # ... and its commands are refused
    answer = '[data-cell="cell-b"] .controls > .answer[data-command="reset"][data-ok="false"]'
    page.wait_for_selector(answer, timeout=WAIT)
    text = page.inner_text(answer)
    assert text.startswith("Refused: reset refused: no reply") and "access control" in text, text
    assert page.get_attribute('[data-cell="cell-b"] .state', "data-state") == "Stopped"

    page.click("#logout-button")
    page.wait_for_selector("#login-button:not([hidden])")
    page.fill("#login-name", "hmi-1")  # an operator principal: its own Zenoh session, the ACL lets it
    page.fill("#login-password", USERS["hmi-1"])
    page.click("#login-button")
    page.wait_for_selector("#logout-button:not([hidden])", timeout=WAIT)
    page.click('[data-cell="cell-b"] button[data-command="reset"]')
    page.wait_for_selector('[data-cell="cell-b"] .state[data-state="Idle"]', timeout=WAIT)
    assert page.get_attribute('[data-cell="cell-a"] .state', "data-state") == "Stopped", "only the cell addressed moved"
    from cellctl.runtime.journal import Journal

    assert b.stop() == 0
    j = Journal(b.journal)
    try:
        operators = [e.data["operator"] for e in j.events(None) if e.kind == "command"]
    finally:
        j.close()
    assert operators == ["hmi-1"], "the monitor's command never reached the cell"
    page.wait_for_selector('[data-cell="cell-b"] .alive:not(.yes)', timeout=WAIT)
