"""The cell's vocabularies, each defined once: PackML states, commands and modes; operator
commands; trip causes and reactions; job phases and statuses; tile states; event kinds; refusal
codes.

String enums compare equal to their values and serialise as them, so the journal, JSON payloads
and configs carry plain words while code names every one of them through its enum. Clients (the
HMI, the CLI, the fault harness) branch on these values, never on message text.
"""

from __future__ import annotations

from enum import IntEnum, StrEnum


class _Labelled(IntEnum):
    @property
    def label(self) -> str:
        return self.name.capitalize()


class State(_Labelled):
    """PackML (ISA-TR88.00.02) states, with their standard numbers."""

    CLEARING = 1
    STOPPED = 2
    STARTING = 3
    IDLE = 4
    SUSPENDED = 5
    EXECUTE = 6
    STOPPING = 7
    ABORTING = 8
    ABORTED = 9
    HOLDING = 10
    HELD = 11
    UNHOLDING = 12
    SUSPENDING = 13
    UNSUSPENDING = 14
    RESETTING = 15
    COMPLETING = 16
    COMPLETE = 17


class Command(_Labelled):
    """PackML commands, with their standard numbers."""

    RESET = 1
    START = 2
    STOP = 3
    HOLD = 4
    UNHOLD = 5
    SUSPEND = 6
    UNSUSPEND = 7
    ABORT = 8
    CLEAR = 9


class Mode(_Labelled):
    PRODUCTION = 1
    MAINTENANCE = 2
    MANUAL = 3


class Operator(StrEnum):
    """Every command an operator (HMI, `cellctl ctl`) may send: the PackML ones and the job's."""

    RESET = "reset"
    START = "start"
    STOP = "stop"
    HOLD = "hold"
    UNHOLD = "unhold"
    SUSPEND = "suspend"
    UNSUSPEND = "unsuspend"
    ABORT = "abort"
    CLEAR = "clear"
    LOAD = "load"
    RESUME = "resume"
    APPROVE = "approve"
    REJECT = "reject"
    DECIDE = "decide"
    MODE = "mode"
    EXCLUDE = "exclude"  # edits of a plan waiting for approval: leave tiles out,
    KEEPOUT = "keepout"  # add or remove keep-out zones (the job plans again),
    REPLAN = "replan"  # or plan again from the same captures
    REREGISTER = "reregister"  # the part was re-clamped or bumped: rescan and move the remaining tiles with it

    @property
    def packml(self) -> Command | None:
        """The PackML command this operator command is, if it is one."""
        return Command.__members__.get(self.name)


PACKML_OPERATOR_COMMANDS: tuple[Operator, ...] = tuple(o for o in Operator if o.packml is not None)
JOB_OPERATOR_COMMANDS: tuple[Operator, ...] = tuple(o for o in Operator if o.packml is None)


class Cause(StrEnum):
    """Why the cell stopped emitting: an interlock input (by its name), or a condition cellctl found.
    Each has a configured reaction (``[interlocks.reactions]``)."""

    DOOR_CLOSED = "door_closed"
    DOOR_LOCKED = "door_locked"
    ESTOP_OK = "estop_ok"
    LIGHT_CURTAIN_OK = "light_curtain_ok"
    FUME_EXTRACTION_OK = "fume_extraction_ok"
    AIR_PRESSURE_OK = "air_pressure_ok"
    LASER_KEY_ON = "laser_key_on"
    LASER_ENABLE = "laser_enable"
    LASER_FAULT = "laser_fault"
    ROBOT_PROTECTIVE_STOP = "robot_protective_stop"
    ROBOT_EMERGENCY_STOP = "robot_emergency_stop"
    DEVICE_LINK = "device_link"
    STALE_READING = "stale_reading"
    LASER_TIMEOUT = "laser_timeout"
    MOVE_TIMEOUT = "move_timeout"
    CAMERA_TIMEOUT = "camera_timeout"
    STANDOFF = "standoff"  # the distance sensors put the part beyond the touch-up limits of the plan
    DISTANCE_SENSOR = "distance_sensor"  # the distance sensors could not be read, or one is stuck
    REGISTRATION = "registration"  # a rescan of a re-clamped part did not register to the job's plan
    RECIPE_MISMATCH = "recipe_mismatch"  # a laser parameter read back other than written: no arming
    INSPECTION = "inspection"  # the part could not be judged after a pass: the operator looks first
    INTERNAL_ERROR = "internal_error"  # a bug caught and made safe: always an abort


# causes that are about a link or cellctl's own readings, not an input of the enclosure
LINK_CAUSES = frozenset({Cause.DEVICE_LINK, Cause.STALE_READING, Cause.LASER_TIMEOUT})


class Reaction(StrEnum):
    """The PackML reaction to a trip, after the laser is off and the robot stopped."""

    HOLD = "hold"
    SUSPEND = "suspend"
    ABORT = "abort"

    @property
    def severity(self) -> int:
        return {"hold": 1, "suspend": 2, "abort": 3}[self.value]

    @property
    def command(self) -> Command:
        return Command[self.name]


def strongest(reactions) -> Reaction:
    """The most severe of ``reactions`` (abort over suspend over hold)."""
    return max((Reaction(r) for r in reactions), key=lambda r: r.severity)


DEFAULT_REACTIONS: dict[Cause, Reaction] = {
    Cause.DOOR_CLOSED: Reaction.SUSPEND,
    Cause.DOOR_LOCKED: Reaction.SUSPEND,
    Cause.LIGHT_CURTAIN_OK: Reaction.SUSPEND,
    Cause.FUME_EXTRACTION_OK: Reaction.SUSPEND,
    Cause.AIR_PRESSURE_OK: Reaction.SUSPEND,
    Cause.ESTOP_OK: Reaction.ABORT,
    Cause.LASER_KEY_ON: Reaction.ABORT,
    Cause.LASER_ENABLE: Reaction.ABORT,
    Cause.LASER_FAULT: Reaction.ABORT,
    Cause.ROBOT_PROTECTIVE_STOP: Reaction.HOLD,
    Cause.ROBOT_EMERGENCY_STOP: Reaction.ABORT,
    Cause.DEVICE_LINK: Reaction.ABORT,
    Cause.STALE_READING: Reaction.ABORT,
    Cause.LASER_TIMEOUT: Reaction.ABORT,
    Cause.MOVE_TIMEOUT: Reaction.ABORT,
    Cause.CAMERA_TIMEOUT: Reaction.HOLD,
    Cause.STANDOFF: Reaction.HOLD,
    Cause.DISTANCE_SENSOR: Reaction.HOLD,
    Cause.REGISTRATION: Reaction.HOLD,
    Cause.RECIPE_MISMATCH: Reaction.ABORT,
    Cause.INSPECTION: Reaction.HOLD,
}
"""What a trip does unless the config says otherwise; internal errors always abort."""


class JobKind(StrEnum):
    """What a job does: strip a part, or commission the cell."""

    STRIP = "strip"
    CALIBRATE_CAMERA = "calibrate_camera"  # hand-eye: the camera on the flange, from a ChArUco board
    CALIBRATE_LASER = "calibrate_laser"  # the focal length and the laser TCP, from marks on a coupon


class Phase(StrEnum):
    """Where a job stands inside Execute (and before and after it)."""

    IDLE = "idle"  # no job
    LOADED = "loaded"
    INTERLOCKS = "interlocks"
    SCAN = "scan"
    PLAN = "plan"
    APPROVAL = "approval"
    REGISTER = "register"  # a re-clamped part rescanned and registered to the job's plan
    DECISIONS = "decisions"  # tiles in doubt wait for the operator
    TILES = "tiles"
    INSPECT = "inspect"  # after a pass over a coating layer: rescan, judge what is left, plan the rework
    CALIBRATE = "calibrate"  # a calibration run solves what it captured
    COMPLETE = "complete"
    REJECTED = "rejected"


class JobStatus(StrEnum):
    """A job's status in the journal."""

    LOADED = "loaded"
    SCANNING = "scanning"
    PLANNING = "planning"
    AWAITING_APPROVAL = "awaiting_approval"
    RUNNING = "running"
    HELD = "held"
    SUSPENDED = "suspended"
    COMPLETE = "complete"
    STOPPED = "stopped"
    ABORTED = "aborted"
    REJECTED = "rejected"


ACTIVE_JOB_STATUSES: tuple[JobStatus, ...] = (
    JobStatus.LOADED, JobStatus.SCANNING, JobStatus.PLANNING, JobStatus.AWAITING_APPROVAL, JobStatus.RUNNING,
    JobStatus.HELD, JobStatus.SUSPENDED)
"""A job in one of these when cellctl stops is reopened when it starts again."""


class TileState(StrEnum):
    """A tile's state in the journal. ``firing`` is written (durably) before the laser is armed;
    a tile found ``firing`` after a restart becomes ``in_doubt`` until an operator decides."""

    PLANNED = "planned"
    MOVING = "moving"
    SETTLED = "settled"
    FIRING = "firing"
    DONE = "done"
    IN_DOUBT = "in_doubt"
    SKIPPED = "skipped"


FINISHED_TILE_STATES = frozenset({TileState.DONE, TileState.SKIPPED})


class Decision(StrEnum):
    """An operator's decision on a tile in doubt."""

    REFIRE = "refire"
    SKIP = "skip"


class Event(StrEnum):
    """Kinds of journal entries and of events published to HMIs."""

    JOB = "job"
    PHASE = "phase"
    PLAN = "plan"
    PLAN_REFUSED = "plan_refused"
    PLAN_EDIT = "plan_edit"  # an operator's edit of a plan waiting for approval
    SCAN = "scan"
    TILE = "tile"
    IN_DOUBT = "in_doubt"
    STATE = "state"
    COMMAND = "command"
    FAULT = "fault"
    STANDOFF = "standoff"  # a tile's measured standoff and tilt, and what was done about them
    CALIBRATION = "calibration"  # a calibration run's poses, captures and result
    RECIPE = "recipe"  # a layer's laser recipe written to the source and the scan head, and read back
    INSPECTION = "inspection"  # what an inspection after a pass found, and the rework it planned
    NOTE = "note"
    ERROR = "error"
    STOP = "stop"


class Refusal(StrEnum):
    """Why a command was refused, as a code a client can branch on (the message says it in words)."""

    STATE = "state"  # not allowed in the current PackML state or job phase
    INTERLOCK = "interlock"  # an interlock, a link or a laser fault forbids it now
    MODE = "mode"  # not allowed in the current unit mode
    NO_JOB = "no_job"  # no job loaded, or the loaded one cannot go on
    NOT_FOUND = "not_found"  # a job, a tile or a file it names does not exist
    INVALID = "invalid"  # malformed arguments
    PLAN = "plan"  # a plan that fails its checks
    UNKNOWN = "unknown"  # no such command
    BUSY = "busy"  # the cell is shutting down or cannot take commands now
    INTERNAL = "internal"  # a bug, caught: the command did nothing
