"""Command payload schemas: what passes, and the one-line reason for what does not."""

import json

import pytest

from cellctl.runtime.hmi.keys import COMMANDS, CellKeys, cell_of
from cellctl.runtime.hmi.schema import PayloadError, json_schemas, parse_command


def ok(name, obj):
    return parse_command(name, json.dumps(obj).encode())


def refused(name, payload, max_bytes=65536):
    with pytest.raises(PayloadError) as exc:
        parse_command(name, payload if isinstance(payload, (bytes, type(None))) else json.dumps(payload).encode(), max_bytes)
    return str(exc.value)


def test_valid_payloads_give_operator_and_supervisor_args():
    assert ok("start", {"operator": "anna"}) == ("anna", {})
    empty = {"name": "job", "kind": "strip", "captures": [], "keepouts": []}
    assert ok("load", {"operator": "anna", "job": {"name": "door", "captures": ["caps/a"], "prompts": [[10, 20]]}}) == (
        "anna", {"job": {**empty, "name": "door", "captures": ["caps/a"], "prompts": [[10, 20]]}})
    assert ok("load", {"operator": "anna", "job": {}}) == ("anna", {"job": empty})
    assert ok("load", {"operator": "anna", "job": {"plan": "plan.json"}}) == (
        "anna", {"job": {**empty, "plan": "plan.json"}}), "the HMI takes a plan file as the CLI does"
    assert ok("decide", {"operator": "bo", "tile": 3, "decision": "skip"}) == ("bo", {"tile": 3, "decision": "skip"})
    assert ok("mode", {"operator": "bo", "mode": "maintenance"}) == ("bo", {"mode": "maintenance"})
    assert ok("reject", {"operator": "bo"})[1] == {"reason": "rejected by the operator"}
    assert ok("resume", {"operator": "bo", "job": "J20261201-101010-ab12"})[1] == {"job": "J20261201-101010-ab12",
                                                                             "reregister": False}
    assert ok("start", {"operator": "Anna Müller"})[0] == "Anna Müller"


@pytest.mark.parametrize("name,payload,expected", [
    ("start", None, "start: empty payload"),
    ("start", b"", "start: empty payload"),
    ("start", b"start please", "start: payload is not JSON: Expecting value at line 1 column 1"),
    ("start", b"\xff\xfe{}", "start: payload is not UTF-8 text"),
    ("start", [1, 2], "start: payload must be a JSON object, got an array"),
    ("start", "go", "start: payload must be a JSON object, got a string"),
    ("start", {}, "start: operator: required key is missing"),
    ("start", {"operator": ""}, "start: operator: must be at least 1 character long, got ''"),
    ("start", {"operator": 7}, "start: operator: must be a string, got 7"),
    ("start", {"operator": "anna\nrm -rf"}, "start: operator: must be printable text"),
    ("start", {"operator": "anna", "force": True}, "start: force: unknown key"),
    ("decide", {"operator": "a", "tile": "3", "decision": "skip"}, "decide: tile: must be an integer, got '3'"),
    ("decide", {"operator": "a", "tile": True, "decision": "skip"}, "decide: tile: must be an integer, got True"),
    ("decide", {"operator": "a", "tile": 3.0, "decision": "skip"}, "decide: tile: must be an integer, got 3.0"),
    ("decide", {"operator": "a", "tile": 3, "decision": "burn"}, "decide: decision: must be one of 'refire' or 'skip', got 'burn'"),
    ("mode", {"operator": "a", "mode": "Manual"}, "mode: mode: must be one of"),
    ("load", {"operator": "a"}, "load: job: required key is missing"),
    ("load", {"operator": "a", "job": {"name": 5}}, "load: job.name: must be a string, got 5"),
    ("load", {"operator": "a", "job": {"prompts": [[1]]}}, "load: job.prompts.0: list should have at least 2 items"),
    ("load", {"operator": "a", "job": {"captures": "caps"}}, "load: job.captures: must be a list, got 'caps'"),
    ("resume", {"operator": "a", "job": "../../etc"}, "resume: job: must match"),
    ("frobnicate", {"operator": "a"}, "unknown command 'frobnicate'; known: abort, approve"),
])
def test_refusals_name_the_field(name, payload, expected):
    assert refused(name, payload).startswith(expected)


def test_size_limit_is_checked_before_parsing():
    assert refused("start", b"[" * 70_000) == "start: payload of 70000 bytes is over the limit of 65536 bytes"
    assert refused("start", b"{" + b" " * 2000 + b"}", max_bytes=1024).endswith("over the limit of 1024 bytes")
    assert refused("start", b"[" * 60_000) == "start: payload is nested too deeply"


def test_every_command_has_a_json_schema_that_forbids_unknown_keys():
    schemas = json_schemas()
    assert set(schemas) == set(COMMANDS)
    for name, schema in schemas.items():
        assert schema["type"] == "object" and schema["additionalProperties"] is False, name
        assert "operator" in schema["required"], name
    assert schemas["decide"]["properties"]["decision"]["enum"] == ["refire", "skip"]
    json.dumps(schemas)  # plain JSON, servable as is


def test_keys():
    k = CellKeys("cell-2")
    assert k.cmd("start") == "cellctl/cell-2/cmd/start"
    assert (k.status, k.state, k.alive, k.journal_job("J1")) == (
        "cellctl/cell-2/status", "cellctl/cell-2/state", "cellctl/cell-2/alive", "cellctl/cell-2/journal/J1")
    assert cell_of("cellctl/cell-2/alive") == "cell-2" and cell_of("other/x/y") is None
