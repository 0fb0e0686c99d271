"""The web HMI is a Zenoh client like any third party's: it never imports the supervisor, the
journal, the state machine or the simulated devices, and it serves its page from the package."""

import subprocess
import sys
from pathlib import Path

PKG = Path(__file__).resolve().parents[3] / "cellctl" / "webhmi"


def test_the_web_hmi_imports_no_runtime_and_no_fakes():
    code = ("import sys, cellctl.webhmi.app, cellctl.webhmi.hub, cellctl.webhmi.cli; "
            "print(sorted(m for m in sys.modules if m.startswith(('fakes', 'cellctl.runtime.supervisor', "
            "'cellctl.runtime.journal', 'cellctl.runtime.machine', 'cellctl.runtime.interlocks', 'cellctl.runtime.daemon', 'cellctl.sim.cell'))))")  # noqa: E501
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"
    for f in PKG.rglob("*.py"):  # nor by a string (importlib), which the check above would miss
        text = f.read_text()
        assert "importlib" not in text and "fakes." not in text and "supervisor import" not in text, f


def test_the_page_is_plain_files_with_nothing_from_elsewhere():
    static = PKG / "static"
    assert {p.name for p in static.iterdir()} >= {"index.html", "app.js", "style.css"}
    for f in static.iterdir():
        text = f.read_text()
        assert "http://" not in text.replace('"http://www.w3.org/2000/svg"', "") and "https://" not in text.replace(
            "https://goo.gl", ""), f"{f.name} loads something from another host"
