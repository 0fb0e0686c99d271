"""Key expressions of one cell, in one place, so the server, the client and docs/hmi.md agree."""

from __future__ import annotations

from dataclasses import dataclass

from cellctl.core.vocab import JOB_OPERATOR_COMMANDS, PACKML_OPERATOR_COMMANDS, Operator

ROOT = "cellctl"

# every operator command the supervisor answers, one queryable each under cmd/
PACKML_COMMANDS: tuple[str, ...] = tuple(o.value for o in PACKML_OPERATOR_COMMANDS)
JOB_COMMANDS: tuple[str, ...] = tuple(o.value for o in JOB_OPERATOR_COMMANDS)
COMMANDS: tuple[str, ...] = tuple(o.value for o in Operator)


@dataclass(frozen=True)
class CellKeys:
    cell: str  # validated by CellSection: letters, digits, '-' and '_', so always one key chunk

    @property
    def root(self) -> str:
        return f"{ROOT}/{self.cell}"

    def cmd(self, name: str) -> str:
        return f"{self.root}/cmd/{name}"

    @property
    def cmd_any(self) -> str:
        return f"{self.root}/cmd/**"

    # queryables
    @property
    def status(self) -> str:
        return f"{self.root}/status"

    @property
    def plan(self) -> str:  # also published when a plan is ready for approval
        return f"{self.root}/plan"

    @property
    def plan_png(self) -> str:  # the plan picture's PNG bytes; also published with the plan
        return f"{self.root}/plan/png"

    @property
    def journal(self) -> str:  # the job list; journal/<job> one job's history
        return f"{self.root}/journal"

    def journal_job(self, job: str) -> str:
        return f"{self.root}/journal/{job}"

    @property
    def schema(self) -> str:  # the JSON schema of every command payload
        return f"{self.root}/schema"

    # publications
    @property
    def state(self) -> str:
        return f"{self.root}/state"

    @property
    def progress(self) -> str:
        return f"{self.root}/progress"

    @property
    def events(self) -> str:
        return f"{self.root}/events"

    @property
    def interlocks(self) -> str:  # the interlock inputs and the laser enable, on every change
        return f"{self.root}/interlocks"

    # liveliness
    @property
    def alive(self) -> str:
        return f"{self.root}/alive"


ALL_CELLS = CellKeys("*")  # wildcards for an HMI that watches every cell: cellctl/*/state, ...


def cell_of(key: str) -> str | None:
    """The cell id in a cellctl key expression, or None for a key that is not one."""
    parts = str(key).split("/")
    return parts[1] if len(parts) >= 3 and parts[0] == ROOT else None
