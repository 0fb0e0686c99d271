"""Command payloads: one strict schema per command, checked before anything reaches the supervisor.

A payload is a JSON object that names the operator and carries the command's arguments at the top
level, e.g. ``{"operator": "anna"}`` for ``start`` or ``{"operator": "anna", "tile": 12,
"decision": "skip"}`` for ``decide``. The models are pydantic's, so the same definitions give the
JSON Schema an HMI can build its forms from (the ``schema`` queryable, docs/hmi.md).
A refusal names the field and what was expected, on one line, for the person at the HMI.
"""

from __future__ import annotations

import json
from typing import Annotated, Any, Literal

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, ValidationError

from cellctl.runtime.config import format_error
from cellctl.runtime.hmi.keys import COMMANDS, PACKML_COMMANDS
from cellctl.runtime.jobspec import JobSpec

MAX_PAYLOAD = 64 * 1024  # bytes, unless hmi.max_payload says otherwise



def _printable(v: str) -> str:
    if not v.isprintable() or v.strip() != v:
        raise ValueError(f"must be printable text without control characters or outer spaces, got {v!r}")
    return v


Operator = Annotated[str, Field(min_length=1, max_length=64, description="who sends the command; the journal records it"),
                     AfterValidator(_printable)]
Pixel = Annotated[int, Field(ge=0, le=100_000)]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, frozen=True)


class Plain(_Strict):
    """A command without arguments (the PackML commands, approve)."""

    operator: Operator


class Load(_Strict):
    operator: Operator
    job: JobSpec


class Resume(_Strict):
    operator: Operator
    job: str = Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_-]+$", description="a job id from the journal")
    reregister: bool = Field(False, description="the part was re-clamped: rescan and move the remaining tiles with it")


class Reject(_Strict):
    operator: Operator
    reason: str = Field("rejected by the operator", min_length=1, max_length=500)


class Decide(_Strict):
    operator: Operator
    tile: int = Field(ge=1, description="the in-doubt tile's number, from 1, as plan.png and status show it")
    decision: Literal["refire", "skip"]


class Approve(_Strict):
    operator: Operator
    revision: int | None = Field(None, ge=0, description="the plan revision the operator looked at; refused if "
                                 "the plan changed since (every edit makes a new revision)")


class Exclude(_Strict):
    operator: Operator
    tiles: list[Annotated[int, Field(ge=1)]] = Field(min_length=1, max_length=10_000,
                                                     description="tile numbers as plan.png shows them")
    revision: int | None = Field(None, ge=0, description="the plan revision the numbers were read from")


class Keepout(_Strict):
    operator: Operator
    add: list[dict[str, Any]] = Field(default_factory=list, max_length=256,
                                      description="zones to add, as a job's keepouts (docs/planning.md)")
    remove: list[Annotated[int, Field(ge=0)]] = Field(default_factory=list, max_length=256,
                                                      description="indexes of the job's zones to remove")


class ModeArgs(_Strict):
    operator: Operator
    mode: Literal["production", "maintenance", "manual"]


SCHEMAS: dict[str, type[_Strict]] = {
    **{c: Plain for c in PACKML_COMMANDS},
    "load": Load,
    "resume": Resume,
    "approve": Approve,
    "reject": Reject,
    "decide": Decide,
    "mode": ModeArgs,
    "exclude": Exclude,
    "keepout": Keepout,
    "replan": Plain,
    "reregister": Plain,
}
assert set(SCHEMAS) == set(COMMANDS)


class PayloadError(ValueError):
    """A payload that is not a valid command; the message is for the person who sent it."""


def parse_command(name: str, payload: bytes | None, max_bytes: int = MAX_PAYLOAD) -> tuple[str, dict[str, Any]]:
    """Check ``payload`` against the command's schema: (operator, args for Supervisor.run_command)."""
    model = SCHEMAS.get(name)
    if model is None:
        raise PayloadError(f"unknown command {name!r}; known: {', '.join(sorted(COMMANDS))}")
    obj = parse_json_object(payload, max_bytes, f"{name}: ")
    try:
        body = model.model_validate(obj)
    except ValidationError as exc:
        errors = exc.errors()
        more = f" (and {len(errors) - 1} more)" if len(errors) > 1 else ""
        raise PayloadError(f"{name}: {format_error(errors[0])}{more}") from None
    args = body.model_dump(mode="json", exclude={"operator"}, exclude_none=True)
    return body.operator, args


def parse_json_object(payload: bytes | None, max_bytes: int, prefix: str = "") -> dict[str, Any]:
    """A JSON object of at most ``max_bytes``, or PayloadError saying why not."""
    if payload is None or len(payload) == 0:
        raise PayloadError(f'{prefix}empty payload: send a JSON object with the operator, e.g. {{"operator": "anna"}}')
    if len(payload) > max_bytes:
        raise PayloadError(f"{prefix}payload of {len(payload)} bytes is over the limit of {max_bytes} bytes")
    try:
        text = payload.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise PayloadError(f"{prefix}payload is not UTF-8 text (byte {exc.start})") from None
    try:
        obj = json.loads(text)
    except json.JSONDecodeError as exc:
        raise PayloadError(f"{prefix}payload is not JSON: {exc.msg} at line {exc.lineno} column {exc.colno}") from None
    except RecursionError:
        raise PayloadError(f"{prefix}payload is nested too deeply") from None
    if not isinstance(obj, dict):
        kind = {list: "an array", str: "a string", bool: "a boolean", int: "a number", float: "a number"}.get(type(obj), "null")
        raise PayloadError(f"{prefix}payload must be a JSON object, got {kind}")
    return obj


def json_schemas() -> dict[str, Any]:
    """The JSON Schema of every command payload, keyed by command name."""
    return {name: model.model_json_schema() for name, model in SCHEMAS.items()}
