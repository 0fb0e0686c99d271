"""The layers hold by string too: import-linter (pyproject.toml) sees imports, not the module names
a registry or ``importlib`` resolves at run time. So every import and every string in the code below
the simulation harness (docstrings and comments aside) is searched for a name of the fakes, and the
drivers' for a name of the runtime."""

from __future__ import annotations

import ast
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
# below the fakes, which reach the runtime only through the cellctl.drivers entry points (pyproject.toml)
RUNTIME_SIDE = ["cellctl/core", "cellctl/calibration", "cellctl/perception", "cellctl/planning", "cellctl/runtime",
                "drivers"]
FAKES = re.compile(r"^fakes$|\bfakes\s*[.:]\s*\w")  # "fakes", fakes.world, "fakes.distance:FakeDistanceSensors"
RUNTIME = re.compile(r"^cellctl\.(runtime|sim|cli|webhmi|tools)\b|\bcellctl\.(runtime|sim|cli|webhmi|tools)[.:]\w")


def _names(path: Path) -> list[tuple[int, str]]:
    """(line, text) of every imported module and every string constant that is not a docstring."""
    tree = ast.parse(path.read_text())
    docstrings = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)) and node.body:
            first = node.body[0]
            if isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant):
                docstrings.add(id(first.value))
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.append((node.lineno, node.module))
        elif isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in docstrings:
            out.append((node.lineno, node.value))
    return out


def _found(folders: list[str], pattern: re.Pattern) -> list[str]:
    return [f"{p.relative_to(ROOT)}:{line}: {text!r}" for folder in folders for p in sorted((ROOT / folder).rglob("*.py"))
            for line, text in _names(p) if pattern.search(text)]


def test_runtime_planning_perception_and_drivers_never_name_the_fakes():
    found = _found(RUNTIME_SIDE, FAKES)
    assert not found, "\n".join(found)


def test_drivers_never_name_the_runtime():
    found = _found(["drivers"], RUNTIME)
    assert not found, "\n".join(found)


def test_the_search_finds_what_it_is_for(tmp_path):
    code = tmp_path / "m.py"
    code.write_text('"""About fakes.world, in a docstring."""\nimport importlib\nimport fakes\n'
                    "from fakes.world import SimWorld\n\n\ndef f():\n    '''fakes.x here is documentation'''\n"
                    "    importlib.import_module('fakes.world')  # fakes.y in a comment\n"
                    "    return {'fake': 'fakes.distance:FakeDistanceSensors', 'r': 'cellctl.runtime.config'}\n")
    texts = [t for _, t in _names(code)]
    assert [t for t in texts if FAKES.search(t)] == ["fakes", "fakes.world", "fakes.world", "fakes.distance:FakeDistanceSensors"]
    assert [t for t in texts if RUNTIME.search(t)] == ["cellctl.runtime.config"]
