"""HMI benchmarks on loopback, printed (no assertions): this process is the client, `cellctl run`
on the simulated cell is the daemon in another process.

- command round trip: query cellctl/<cell>/cmd/mode (validated, run by the supervisor, journaled
  with a durable commit, answered) from here and back; target median < 2 ms, p99 < 10 ms;
- status round trip, and the baseline: a bare Zenoh queryable in a third process answering the
  same way, measured in the same run, so the figures say what cellctl adds to the transport;
- state change to publication received: the `ts` stamped in the daemon when the state changed
  against the time this process receives it (one clock, one machine); target p99 < 10 ms;
- daemon start (process spawned) to READY=1 on the simulated cell: target < 3 s;
- the daemon's resident memory after start and after the runs.

    .venv/bin/python benches/bench_hmi.py [--n 1000]
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from cellctl.runtime.hmi.client import HmiClient
from cellctl.runtime.hmi.keys import CellKeys

BASELINE = r"""
import json, sys, zenoh, threading
c = zenoh.Config()
c.insert_json5("mode", '"peer"'); c.insert_json5("listen/endpoints", json.dumps([sys.argv[1]]))
c.insert_json5("scouting/multicast/enabled", "false")
s = zenoh.open(c)
q = s.declare_queryable("bench/echo", lambda q: q.reply("bench/echo", b'{"ok": true}'))
print("ready", flush=True)
sys.stdin.read()
s.close()
"""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def stats(samples: list[float]) -> str:
    ms = sorted(x * 1000 for x in samples)
    p99 = ms[min(len(ms) - 1, int(0.99 * len(ms)))]
    return f"median {statistics.median(ms):6.3f} ms   p99 {p99:6.3f} ms   max {ms[-1]:6.2f} ms   (n={len(ms)})"


def rss_mb(pid: int) -> float:
    for line in open(f"/proc/{pid}/status"):
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def round_trips(client: HmiClient, selector: str, payload: bytes | None, n: int) -> list[float]:
    for _ in range(20):  # warm up
        client.replies(selector, payload)
    out = []
    for _ in range(n):
        t0 = time.perf_counter()
        [reply] = client.replies(selector, payload)
        out.append(time.perf_counter() - t0)
        if not reply.get("ok"):
            raise SystemExit(f"{selector}: {reply}")
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=1000, help="round trips per measurement")
    ap.add_argument("--changes", type=int, default=300, help="state changes to time")
    args = ap.parse_args()

    tmp = Path(tempfile.mkdtemp(prefix="bench-hmi-"))
    notify_path = str(tmp / "notify")
    notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    notify.bind(notify_path)
    notify.settimeout(30)
    port, base_port = free_port(), free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    env = dict(os.environ, NOTIFY_SOCKET=notify_path, STATE_DIRECTORY=str(tmp / "state"))
    cmd = [sys.executable, "-m", "cellctl", "run", "--set", "camera.width=320", "--set", "camera.height=240",
           "--set", f"hmi.listen=['{endpoint}']", "--set", "log.level='warning'"]
    t0 = time.monotonic()
    daemon = subprocess.Popen(cmd, env=env, cwd=ROOT, stderr=open(tmp / "daemon.log", "w"))
    baseline = subprocess.Popen([sys.executable, "-c", BASELINE, f"tcp/127.0.0.1:{base_port}"], stdin=subprocess.PIPE,
                                stdout=subprocess.PIPE, text=True)
    try:
        while not notify.recv(4096).startswith(b"READY=1"):
            pass
        ready_s = time.monotonic() - t0
        baseline.stdout.readline()
        rss_start = rss_mb(daemon.pid)
        print(f"cellctl HMI benchmarks, loopback, {os.cpu_count()} CPUs, {args.n} round trips each")
        print(f"  daemon start to READY=1 (sim cell)     {ready_s * 1000:8.1f} ms        target < 3000 ms")
        print(f"  daemon memory after start (RSS)        {rss_start:8.1f} MiB")

        k = CellKeys("sim-1")
        with HmiClient.connect([f"tcp/127.0.0.1:{base_port}"]) as bare:
            base = round_trips(bare, "bench/echo", b'{"operator": "bench"}', args.n)
        with HmiClient.connect([endpoint]) as c:
            body = json.dumps({"operator": "bench", "mode": "production"}).encode()
            cmd_rtt = round_trips(c, k.cmd("mode"), body, args.n)
            status_rtt = round_trips(c, k.status, None, args.n)
            refused_rtt = round_trips(c, k.schema, None, max(100, args.n // 10))
            print(f"  baseline: bare Zenoh query, 3rd proc   {stats(base)}")
            print(f"  command round trip (cmd/mode)          {stats(cmd_rtt)}   target median < 2, p99 < 10")
            print(f"  status round trip                      {stats(status_rtt)}")
            print(f"  schema round trip (14 KiB reply)       {stats(refused_rtt)}")

            # state changes: Stopped -reset-> Resetting -> Idle -stop-> Stopping -> Stopped ...
            lat: list[float] = []
            got: queue.Queue = queue.Queue()
            c.watch(lambda kind, m: got.put((time.time(), m)) if kind == "state" else None, "sim-1")
            time.sleep(0.3)
            while not got.empty():
                got.get()
            for i in range(args.changes // 2):
                name = "reset" if i % 2 == 0 else "stop"
                want = "Idle" if name == "reset" else "Stopped"
                reply = c.command("sim-1", name, operator="bench")
                if not reply["ok"]:
                    raise SystemExit(f"{name}: {reply}")
                while True:
                    t_recv, m = got.get(timeout=5)
                    lat.append(t_recv - m["ts"])
                    if m["state"] == want:
                        break
            print(f"  state change to publication received   {stats(lat)}   target p99 < 10")
        rss_end = rss_mb(daemon.pid)
        print(f"  daemon memory after the runs (RSS)     {rss_end:8.1f} MiB")
        daemon.send_signal(signal.SIGTERM)
        print(f"  SIGTERM to exit                        exit code {daemon.wait(30)}")
    finally:
        for p in (daemon, baseline):
            if p.poll() is None:
                p.kill()
                p.wait()
        notify.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
