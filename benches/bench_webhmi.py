"""Web HMI benchmarks on loopback, printed (no assertions): `cellctl run` on the simulated cell and
`cellctl hmi` in their own processes, the page in Debian's headless chromium (playwright).

- page load to first state shown: from the navigation's start to the page showing the first
  cell's PackML state (the page's own clock), over --loads fresh pages; goal <= 1 s. Baseline,
  same run: a static file's navigation from the same server, to its load event;
- a state change on the cell to the page: the `ts` the daemon stamps on each state publication
  against when the page has shown it (one clock, one machine), over --changes changes (reset and
  stop, each gives two); goal p99 <= 200 ms. Baseline, same run: the same publications received
  by a plain Zenoh subscriber in this process.

    .venv/bin/python benches/bench_webhmi.py [--changes 200] [--loads 10]
"""

from __future__ import annotations

import argparse
import os
import queue
import shutil
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from cellctl.runtime.hmi.client import HmiClient, Publications


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def stats(ms: list[float]) -> str:
    ms = sorted(ms)
    p99 = ms[min(len(ms) - 1, int(0.99 * len(ms)))]
    return f"median {statistics.median(ms):7.1f} ms   p99 {p99:7.1f} ms   max {ms[-1]:7.1f} ms   (n={len(ms)})"


def start_daemon(tmp: Path, endpoint: str) -> subprocess.Popen:
    args = [sys.executable, "-m", "cellctl", "run"]
    for o in ("camera.width=320", "camera.height=240", "sim.time_scale=0", f"hmi.listen=['{endpoint}']"):
        args += ["--set", o]
    log = open(tmp / "daemon.log", "w")
    proc = subprocess.Popen(args, env=dict(os.environ, STATE_DIRECTORY=str(tmp / "state")), stdout=subprocess.DEVNULL,
                            stderr=log)
    deadline = time.monotonic() + 120
    while '"cellctl ready"' not in (tmp / "daemon.log").read_text():
        if proc.poll() is not None or time.monotonic() > deadline:
            raise SystemExit(f"daemon did not start:\n{(tmp / 'daemon.log').read_text()[-2000:]}")
        time.sleep(0.05)
    return proc


def start_hmi(endpoint: str) -> tuple[subprocess.Popen, str]:
    proc = subprocess.Popen([sys.executable, "-m", "cellctl", "hmi", "--connect", endpoint, "--listen", "127.0.0.1:0"],
                            stdout=subprocess.PIPE, text=True)
    lines: queue.Queue = queue.Queue()
    threading.Thread(target=lambda: lines.put(proc.stdout.readline()), daemon=True).start()
    line = lines.get(timeout=120)
    if "serving http://" not in line:
        raise SystemExit(f"cellctl hmi did not start: {line!r}")
    return proc, line.split("serving ", 1)[1].split()[0]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--changes", type=int, default=200)
    ap.add_argument("--loads", type=int, default=10)
    args = ap.parse_args()
    chromium = shutil.which("chromium")
    if chromium is None:
        raise SystemExit("chromium is not installed (apt-get install chromium)")
    from playwright.sync_api import sync_playwright

    tmp = Path(tempfile.mkdtemp(prefix="bench-webhmi-"))
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    daemon = start_daemon(tmp, endpoint)
    hmi, url = start_hmi(endpoint)
    pw = sync_playwright().start()
    browser = pw.chromium.launch(executable_path=chromium, args=["--no-sandbox", "--disable-gpu"])
    try:
        # --- page load to first state shown ------------------------------------------------------
        first, static = [], []
        for _ in range(args.loads + 1):
            page = browser.new_page()
            page.goto(url + "static/style.css")
            static.append(page.evaluate("performance.getEntriesByType('navigation')[0].loadEventEnd"))
            page.goto(url)
            page.wait_for_function("window.cellctlHmi && window.cellctlHmi.firstState !== null", timeout=30_000)
            first.append(page.evaluate("window.cellctlHmi.firstState"))
            page.close()
        first, static = first[1:], static[1:]  # the first includes the browser's own warm-up
        print(f"page load to first state shown   {stats(first)}   goal <= 1000 ms")
        print(f"  baseline: a static file's load  {stats(static)}")

        # --- state changes to the page -----------------------------------------------------------
        page = browser.new_page()
        page.goto(url)
        page.wait_for_selector('[data-cell="sim-1"] .state[data-state]:not([data-state=""])', timeout=30_000)
        with HmiClient.connect([endpoint], timeout=5.0) as client:
            inbox = Publications()
            received: dict[float, float] = {}

            def watch(kind: str, msg: dict) -> None:
                if kind == "state" and msg.get("ts"):
                    received.setdefault(msg["ts"], time.time())
                inbox(kind, msg)

            client.watch(watch, "sim-1")
            state = client.status("sim-1")[0]["state"]
            if state not in ("Stopped", "Idle"):
                client.command("sim-1", "abort", operator="bench")
                inbox.wait(lambda k, m: k == "state" and m.get("state") == "Aborted", 30)
                client.command("sim-1", "clear", operator="bench")
                inbox.wait(lambda k, m: k == "state" and m.get("state") == "Stopped", 30)
                state = "Stopped"
            t_start = time.time()
            changes = 0
            while changes < args.changes:
                cmd, target = ("reset", "Idle") if state == "Stopped" else ("stop", "Stopped")
                reply = client.command("sim-1", cmd, operator="bench")
                if not reply.get("ok"):
                    raise SystemExit(f"{cmd}: {reply}")
                inbox.wait(lambda k, m, t=target: k == "state" and m.get("state") == t and m["ts"] > t_start, 30)
                state, changes = target, changes + 2
            time.sleep(0.5)
            shown = page.evaluate("window.cellctlHmi.shown")
        on_page: dict[float, float] = {}
        for s in shown:
            if s.get("ts") and s["ts"] >= t_start:
                on_page.setdefault(s["ts"], s["at"])
        ts = [t for t in received if t >= t_start]
        missing = [t for t in ts if t not in on_page]
        print(f"state change to the page         {stats([(on_page[t] - t) * 1000 for t in ts if t in on_page])}   "
              f"goal p99 <= 200 ms" + (f"   ({len(missing)} of {len(ts)} never shown)" if missing else ""))
        print(f"  baseline: a Zenoh subscriber    {stats([(received[t] - t) * 1000 for t in ts])}")
    finally:
        browser.close()
        pw.stop()
        for proc in (hmi, daemon):
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(30)
            except subprocess.TimeoutExpired:
                proc.kill()
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
