"""What a job is asked to do: one model for the HMI's payloads, `cellctl ctl load`, `cellctl sim` and
the supervisor, so a job validated in one place is valid in all (and its JSON Schema is the HMI's).
"""

from __future__ import annotations

from typing import Annotated, Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from cellctl.core.errors import CommandRefused, PlanError
from cellctl.core.vocab import JobKind, Refusal

Pixel = Annotated[int, Field(ge=0, le=100_000)]
Text100 = Annotated[str, Field(min_length=1, max_length=100)]
QUALITY_FIELDS = ("work_order", "part_serial", "notes")
Path = Annotated[str, Field(min_length=1, max_length=4096)]


class JobSpec(BaseModel):
    """A job: scan with the cell's views (no captures, no plan), plan from captures taken earlier,
    or execute a plan file made earlier."""

    model_config = ConfigDict(extra="forbid", strict=True, frozen=True)

    name: str = Field("job", min_length=1, max_length=200)
    kind: JobKind = Field(JobKind.STRIP, strict=False, description="strip a part (the default), or calibrate the camera or the laser")
    captures: tuple[Path, ...] = Field(
        (), max_length=64, description="capture folders or recordings on the cell PC instead of scanning; empty: scan")
    prompts: tuple[Annotated[list[Pixel], Field(min_length=2, max_length=2)], ...] | None = Field(
        None, max_length=64, description="one [u, v] prompt pixel per capture; default the config's prompt")
    plan: Path | None = Field(None, description="a plan.json to execute instead of scanning and planning")
    stack: Annotated[str, Field(pattern=r"^[A-Za-z0-9_.-]{1,64}$")] | None = Field(
        None, description="the coating stack to strip, layer by layer, each with its recipe and an inspection "
        "after every pass (docs/inspection.md); default the config's process.stack")
    # the part's quality record (cellctl/quality): which work order, which part, what the operator noted
    work_order: Text100 | None = None
    part_serial: Text100 | None = None
    notes: Annotated[str, Field(min_length=1, max_length=4000)] | None = None
    keepouts: tuple[dict[str, Any], ...] = Field(
        (), max_length=256, description="zones the beam never enters: {\"capture\": N, \"pixels\": [[u, v], ...]} "
        "or {\"frame\": \"base\", \"points\": [[x, y, z], ...]} (docs/planning.md)")

    @model_validator(mode="before")
    @classmethod
    def _lists(cls, data: Any) -> Any:
        """JSON has lists where the model keeps tuples (strict mode takes no list for a tuple)."""
        if isinstance(data, dict):
            data = dict(data)
            for key in QUALITY_FIELDS:  # text as typed, without its outer spaces
                if isinstance(data.get(key), str):
                    data[key] = data[key].strip() or None
            for key in ("captures", "keepouts"):
                if isinstance(data.get(key), list):
                    data[key] = tuple(data[key])
            if isinstance(data.get("prompts"), list):
                data["prompts"] = tuple(list(p) if isinstance(p, tuple) else p for p in data["prompts"])
        return data

    @model_validator(mode="after")
    def _one_source(self) -> JobSpec:
        if self.plan is not None and self.captures:
            raise ValueError("give either captures or a plan, not both")
        if self.kind != JobKind.STRIP and (self.plan is not None or self.captures or self.keepouts or self.stack):
            raise ValueError(f"a {self.kind} job takes no captures, plan or keepouts: it plans its own run")
        if self.plan is not None and self.keepouts:
            raise ValueError("keepouts are planned around: a plan file has its own (plan it with cellctl plan --keepout)")
        return self

    @field_validator("keepouts")
    @classmethod
    def _zones(cls, v: tuple[dict[str, Any], ...]) -> tuple[dict[str, Any], ...]:
        from cellctl.planning.keepout import parse_keepouts

        try:
            parse_keepouts(list(v), "zone")
        except PlanError as exc:
            raise ValueError(str(exc)) from None
        return v

    def to_dict(self) -> dict[str, Any]:
        return self.model_dump(mode="json", exclude_none=True)

    @classmethod
    def parse(cls, data: Any) -> JobSpec:
        """A job from a command's arguments; CommandRefused (invalid) naming the field otherwise."""
        from cellctl.runtime.config import format_error

        if data is None:
            return cls()
        try:
            return cls.model_validate(data)
        except ValidationError as exc:
            errors = exc.errors()
            err = {**errors[0], "loc": ("job", *errors[0]["loc"])}
            raise CommandRefused(format_error(err), Refusal.INVALID) from None
