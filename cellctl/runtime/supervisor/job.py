"""The job: load and reopen, then inside Execute its phases in order: interlock check, scan (or a
plan file), plan, operator approval, tiles; and what progress, status and the report say of it."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import structlog

from cellctl.core import geometry
from cellctl.core.errors import CaptureError, CommandRefused, DeviceTimeout, PlanError
from cellctl.core.vocab import Cause, Command, Event, JobKind, JobStatus, Phase, Refusal, State, TileState
from cellctl.planning.plan import Plan, load_plan, plan_from_json
from cellctl.runtime.jobspec import JobSpec
from cellctl.runtime.ledger import TileLedger
from cellctl.runtime.supervisor.calibrate import CalibrationRuns
from cellctl.runtime.supervisor.context import CellContext
from cellctl.runtime.supervisor.devices import quiet
from cellctl.runtime.supervisor.layers import LayerSteps
from cellctl.runtime.supervisor.reporting import Fault, Interrupted

_log = structlog.get_logger(__name__)

ENDED_PHASES = frozenset({Phase.COMPLETE, Phase.REJECTED})


@dataclass
class JobRun:
    """The job the cell holds: its spec, its plan once there is one, and where it stands. Tile states
    are not here: they live in the journal (``ledger``)."""

    id: str
    spec: JobSpec
    ledger: TileLedger
    plan: Plan | None = None
    surface: Any = None  # the surface model the plan was made on, while it is in memory (standoff checks)
    plan_files: dict[str, str] = field(default_factory=dict)
    approved: bool = False
    rejected: str | None = None
    captures: list | None = None  # the scan's captures, while in memory: a replan needs no new scan
    prompts: list | None = None  # a prompt pixel per capture, further views' included
    keepouts: list[dict] = field(default_factory=list)  # the zones the next plan honours (the spec's, as edited)
    revision: int = 0  # counts the plans an operator was shown: approve and exclude name the one they saw
    replan: str | None = None  # why the plan waiting for approval is to be made again
    run: dict | None = None  # a calibration run's poses or marks, as the operator approves them
    fired_poses: dict[int, tuple] = field(default_factory=dict)  # tile number -> the pose it fired from
    result: dict | None = None  # what a calibration run wrote
    reregister: bool = False  # rescan before the next tile and move the remaining tiles with the part
    stack: str | None = None  # the coating stack stripped layer by layer (layers.py); None: one recipe-less pass
    recipe: Any = None  # the LaserRecipe the devices hold and read back for the tiles now firing
    readback: dict | None = None  # what the source and the scan head read back of it
    first_scan: list | None = None  # the first scan's captures: the inspection learns the part's shading from them
    passes: list[dict] = field(default_factory=list)  # per layer and pass: recipe, tiles, what was left after it
    phase: Phase = Phase.LOADED
    phase_times: dict[str, float] = field(default_factory=dict)
    started: float | None = None
    tile_seconds: list[float] = field(default_factory=list)
    laser_on_s: float = 0.0  # seconds from fire to the tile's end, over every tile fired by this daemon


class JobRunner:
    def __init__(self, ctx: CellContext, loaded, out_dir: Path, flat_out: bool, checkpoint: Callable[[], None],
                 tiles, planner, resolve: Callable[[str], Path]):
        self.ctx = ctx
        self.loaded = loaded
        self.out_dir = out_dir
        self.flat_out = flat_out
        self._checkpoint = checkpoint
        self.tiles = tiles  # TileExecutor
        self.planner = planner  # PlanWorker
        self._resolve = resolve
        self.job: JobRun | None = None
        self.calibration = CalibrationRuns(ctx, self, tiles, loaded.base_dir)
        self.layers = LayerSteps(self)

    # --- what the acting states tell the job ------------------------------------------------------------
    def started(self) -> None:
        if self.job and self.job.started is None:
            self.job.started = time.monotonic()

    def set_status(self, status: JobStatus, message: str | None = None) -> None:
        if self.job:
            self.ctx.journal.set_status(self.job.id, status, message)

    def completed(self) -> None:
        if self.job:
            self.set_status(JobStatus.COMPLETE)
            self.job.phase = Phase.COMPLETE
            self.ctx.journal.store_report(self.job.id, self.report())

    def ended(self, status: JobStatus) -> None:
        """Stopped or aborted: the journal says so, unless the job had already ended."""
        if self.job and self.job.phase not in ENDED_PHASES:
            self.set_status(status)

    def firing_phase(self) -> bool:
        return self.job is not None and self.job.phase == Phase.TILES

    # --- load and reopen ---------------------------------------------------------------------------------
    def load(self, spec: JobSpec) -> str:
        missing = [k for k in self.ctx.config.job.require if not getattr(spec, k)]
        if missing and spec.kind == JobKind.STRIP:
            raise CommandRefused(f"Load refused: job.{missing[0]} is required on this cell ([job] require)",
                                 Refusal.INVALID)
        for c in spec.captures:
            if not self._resolve(c).exists():
                raise CommandRefused(f"Load refused: capture {c!r} does not exist", Refusal.NOT_FOUND)
        if spec.plan is not None:
            self.check_plan_file(spec.plan, reach=False)
        stack = self.layers.stack_for(spec) if spec.kind == JobKind.STRIP else None
        journal = self.ctx.journal
        if self.job is not None and self.job.phase not in ENDED_PHASES:
            journal.set_status(self.job.id, JobStatus.STOPPED, f"job replaced by a new job {spec.name!r}")
        job_id = journal.create_job(self.ctx.config.cell.id, spec.name, spec.to_dict())
        self.job = JobRun(job_id, spec, TileLedger(journal, job_id), keepouts=list(spec.keepouts), stack=stack)
        self.ctx.emit("event", {"kind": Event.JOB, "job": job_id, "message": f"job {spec.name!r} loaded"})
        return f"job {job_id} loaded"

    def recover(self) -> None:
        unfinished = self.ctx.journal.unfinished_jobs()
        if unfinished:
            self.reopen(unfinished[0].id)

    def reopen(self, job_id: str) -> bool:
        """Make the journal's job ``job_id`` the cell's job again; False for one that is not resumed."""
        journal = self.ctx.journal
        rec = journal.job(job_id)
        doubt = journal.recover(job_id)
        spec = JobSpec.parse(rec.spec)
        if spec.kind != JobKind.STRIP:  # its captures and approval were for a cell that has since restarted
            journal.set_status(job_id, JobStatus.STOPPED, f"{spec.kind} run not resumed after a restart: start it again")
            return False
        try:
            stack = self.layers.stack_for(spec)
        except CommandRefused as exc:  # the config lost the job's stack since: the job cannot go on as it was
            journal.set_status(job_id, JobStatus.STOPPED, f"not resumed: {str(exc).removeprefix('Load refused: ')}")
            return False
        run = JobRun(rec.id, spec, TileLedger(journal, job_id), keepouts=list(spec.keepouts), stack=stack)
        if rec.plan:
            run.plan = plan_from_json(rec.plan, f"journal {job_id}")
            first = run.plan.first_number  # a later pass's plan: the earlier passes' tiles say nothing of it
            run.approved = rec.status in (JobStatus.RUNNING, JobStatus.HELD, JobStatus.SUSPENDED) or any(
                t.state != TileState.PLANNED for t in run.ledger.tiles() if t.seq >= first)
            run.phase = Phase.TILES if run.approved else Phase.APPROVAL
        if stack is not None:
            run.passes = self.layers.passes_from_journal(run)
        self.job = run
        journal.event(job_id, Event.JOB, f"job reopened ({len(doubt)} tile(s) in doubt)", {"in_doubt": doubt},
                      durable=True)
        _log.info("job reopened", job=job_id, in_doubt=doubt, phase=run.phase)
        self.ctx.emit("event", {"kind": Event.JOB, "job": job_id, "message": "job reopened", "in_doubt": doubt})
        return True

    def why_no_start(self) -> str | None:
        """Why Start has no job to run, in words that say what to do next; None when it has one."""
        job = self.job
        if job is not None and job.phase == Phase.REJECTED:
            return (f"job {job.id} ({job.spec.name!r}) was rejected ({job.rejected}); load a job again "
                    "(`cellctl ctl load ...`)")
        if job is not None and job.phase == Phase.COMPLETE:
            return f"job {job.id} ({job.spec.name!r}) is complete; load the next job (`cellctl ctl load ...`)"
        if job is None:
            last = self.ctx.journal.jobs(limit=1)
            if last and last[0].status == JobStatus.ABORTED:
                # an aborted job goes on only by an operator's explicit choice after a restart
                return (f"no job loaded: job {last[0].id} ({last[0].name!r}) was aborted and cellctl has restarted "
                        f"since; `cellctl ctl resume job={last[0].id}` reopens it, or load a new job")
            return "no job loaded (load a job first)"
        return None

    # --- Execute --------------------------------------------------------------------------------------------
    def phase(self, name: Phase) -> None:
        assert self.job is not None
        self.job.phase = name
        self.job.phase_times.setdefault(name, 0.0)
        self.ctx.journal.event(self.job.id, Event.PHASE, f"phase {name}")
        self.ctx.emit("progress", self.progress())

    def timed(self, name: Phase, fn: Callable[[], Any]) -> Any:
        self.phase(name)
        t0 = time.perf_counter()
        try:
            return fn()
        finally:
            assert self.job is not None
            self.job.phase_times[name] = self.job.phase_times.get(name, 0.0) + time.perf_counter() - t0

    def execute(self) -> None:
        """The job's phases, in Execute; returns when every tile is done or skipped."""
        job = self.job
        if job is None:
            raise Fault(Cause.INTERNAL_ERROR, "Execute without a job")
        self._checkpoint()
        self.set_status(JobStatus.RUNNING if job.approved else JobStatus.SCANNING)
        if job.spec.kind != JobKind.STRIP:
            self.timed(Phase.INTERLOCKS, self._check_interlocks)
            run = self.calibration.camera if job.spec.kind == JobKind.CALIBRATE_CAMERA else self.calibration.laser
            run(job, self._checkpoint)
            self._checkpoint()
            self.ctx.machine.state_complete(State.EXECUTE)
            return
        if job.plan is None:
            self.timed(Phase.INTERLOCKS, self._check_interlocks)
            if job.spec.plan is not None:
                self.timed(Phase.PLAN, self._load_plan_file)
            else:
                job.captures = self.timed(Phase.SCAN, self._scan)
                job.first_scan = list(job.captures)
                self.timed(Phase.PLAN, lambda: self._plan(job.captures))
        while not job.approved:
            self.timed(Phase.APPROVAL, self.await_approval)
            if job.replan and not job.approved:  # an operator's edit: plan again, from the same captures
                _log.info("planning again", job=job.id, why=job.replan)
                job.replan = None
                if job.captures is None:  # reopened after a restart: the captures are gone
                    job.captures = self.timed(Phase.SCAN, self._scan)
                self.timed(Phase.PLAN, lambda: self._plan(job.captures))
        reregister = lambda: self.timed(Phase.REGISTER, self._reregister)
        if job.reregister:
            reregister()
        if job.stack is not None:
            self.layers.write_recipe(job)
        self.timed(Phase.TILES, lambda: self.tiles.run(job, job.ledger, self._tile_done, reregister=reregister))
        while job.stack is not None and self.layers.next_pass(job):  # inspect, rework, next layer
            self.layers.write_recipe(job)
            self.timed(Phase.TILES, lambda: self.tiles.run(job, job.ledger, self._tile_done, reregister=reregister))
        self._checkpoint()
        self.ctx.machine.state_complete(State.EXECUTE)

    def _tile_done(self, seconds: float) -> None:
        assert self.job is not None
        self.job.tile_seconds.append(seconds)
        self.ctx.emit("progress", self.progress())

    def _check_interlocks(self) -> None:
        self._checkpoint()
        blocked = self.ctx.monitor.check()
        if blocked is not None:
            self.ctx.await_reaction(blocked[0], f"interlock check: {blocked[1]}")
        self.ctx.journal.event(self.job.id if self.job else None, Event.NOTE, "interlocks OK")

    def check_plan_file(self, name: str, reach: bool) -> Plan:
        """A plan file, checked as a fresh plan is: schema, this cell's laser, the workspace and, with
        ``reach``, the robot's own reach check for every pose. Raises CommandRefused naming the tile."""
        from cellctl.planning.checks import check_plan_for

        path = self._resolve(name)
        if not path.is_file():
            raise CommandRefused(f"Load refused: plan {name!r} does not exist", Refusal.NOT_FOUND)
        try:
            plan = load_plan(path)
            check_plan_for(plan, self.ctx.config, self.ctx.devices.robot.check_reachable if reach else None, str(path))
        except PlanError as exc:
            raise CommandRefused(f"Load refused: {exc}", Refusal.PLAN) from None
        return plan

    def _load_plan_file(self) -> None:
        """A plan made earlier (``cellctl plan``) instead of scanning: checked as a fresh plan is,
        the robot's reach included, before any tile fires."""
        from cellctl.planning.outputs import write_plan_files

        job = self.job
        assert job is not None and job.spec.plan is not None
        self._checkpoint()
        self.tiles.robot_ok(self.ctx.devices.robot.read_state())  # a stopped robot calls every pose unreachable
        try:
            plan = self.check_plan_file(job.spec.plan, reach=True)
        except CommandRefused as exc:
            self.refuse(str(exc).removeprefix("Load refused: "))
        # the operator approves it on its picture, numbered as the journal will number its tiles
        files = write_plan_files(plan, self.job_dir(), self.ctx.config,
                                 title=f"Plan file {Path(job.spec.plan).name} for job {job.spec.name} ({job.id})")
        self.store_plan(plan, {"source": str(self._resolve(job.spec.plan)), **{k: str(v) for k, v in files.items()}})

    def refuse(self, why: str) -> None:
        job = self.job
        assert job is not None
        job.rejected = why
        job.phase = Phase.REJECTED
        self.set_status(JobStatus.REJECTED, f"plan refused: {why}")
        self.ctx.emit("event", {"kind": Event.PLAN_REFUSED, "job": job.id, "message": why})
        _log.error("plan refused", job=job.id, reason=why)
        self.ctx.safety.laser_off()
        quiet(self.ctx.machine.command, Command.STOP)
        raise Interrupted("plan refused")

    def store_plan(self, plan: Plan, files: dict[str, str]) -> None:
        job = self.job
        assert job is not None
        if job.plan is not None:
            job.revision += 1
        plan = replace(plan, meta={**plan.meta, "revision": job.revision})
        job.plan = plan
        job.plan_files = files
        self.ctx.journal.store_plan(job.id, plan.to_json(), [(t.id, t.pass_) for t in plan.tiles], plan.first_number)
        self.set_status(JobStatus.AWAITING_APPROVAL)
        self.ctx.emit("plan", {"job": job.id, "plan": plan.to_json(), "files": job.plan_files})

    def _camera_pose_for(self, eye, target) -> np.ndarray:
        up = self.ctx.config.up
        T = geometry.look_at(eye, target, up)
        if abs(np.dot(T[:3, 2], up)) > 0.99:  # looking straight along up: any roll will do
            T = geometry.look_at(eye, target, [1.0, 0.0, 0.0])
        return T

    def _scan(self) -> list:
        job = self.job
        assert job is not None
        if job.spec.captures:
            from cellctl.perception.sources import load_captures

            return load_captures([str(self._resolve(c)) for c in job.spec.captures])
        return self.scan_views()

    def scan_views(self) -> list:
        """A capture from each of the cell's camera views (the first scan, and each inspection)."""
        job = self.job
        assert job is not None
        config = self.ctx.config
        cam = config.camera
        T_flange_camera, T_flange_laser = config.T_flange_camera, config.T_flange_laser
        captures = []
        for k, view in enumerate(cam.views):
            self._checkpoint()
            T_base_camera = self._camera_pose_for(view.eye, view.target)
            T_base_tcp = T_base_camera @ geometry.invert(T_flange_camera) @ T_flange_laser
            capture, actual = self._capture_at(geometry.matrix_to_pose(T_base_tcp), f"view {k}")
            captures.append(capture)
            self.ctx.journal.event(job.id, Event.SCAN, f"view {k} captured", {"view": k, "pose": list(actual)})
        return captures

    def _capture_at(self, pose, label: str):
        """Move the camera there, settle, capture (three tries): (capture, the pose it was taken from)."""
        config = self.ctx.config
        cam = config.camera
        self.tiles.move_and_settle(pose)
        self.ctx.dwell(cam.settle_time)
        actual = self.ctx.devices.robot.read_state().tcp_pose
        T_actual = geometry.pose_to_matrix(actual) @ geometry.invert(config.T_flange_laser) @ config.T_flange_camera
        last: Exception | None = None
        for attempt in range(3):
            try:
                return self.ctx.devices.camera.capture(T_actual, cam.capture_timeout), actual
            except DeviceTimeout as exc:
                _log.warning("capture timed out", view=label, attempt=attempt + 1, error=str(exc))
                last = exc
        raise Fault(Cause.CAMERA_TIMEOUT, f"camera: no frame for {label} after 3 tries ({last})")

    def _further_views(self, wanted) -> list[tuple[Any, tuple[int, int]]]:
        """The views perception asked for (what the scan did not see well): each the robot can reach
        is taken, its prompt the image centre (the view looks at the part there)."""
        job = self.job
        assert job is not None
        config = self.ctx.config
        out = []
        for k, (_, _, T, why) in enumerate(wanted):
            self._checkpoint()
            T_base_tcp = np.asarray(T, dtype=float) @ geometry.invert(config.T_flange_camera) @ config.T_flange_laser
            pose = geometry.matrix_to_pose(T_base_tcp)
            unreachable = self.ctx.devices.robot.check_reachable(pose)
            if unreachable:
                self.ctx.journal.event(job.id, Event.SCAN, f"further view {k} not taken: {unreachable}",
                                       {"further_view": k, "pose": list(pose), "why": why})
                continue
            capture, actual = self._capture_at(pose, f"further view {k}")
            intr = capture.intrinsics
            out.append((capture, (intr.width // 2, intr.height // 2)))
            self.ctx.journal.event(job.id, Event.SCAN, f"further view {k} captured ({why})",
                                   {"further_view": k, "pose": list(actual), "why": why})
        return out

    def _plan(self, captures) -> None:
        from cellctl.planning.planner import PlanParams, apply_reach
        from cellctl.runtime.plan_worker import Interrupted as PlanningInterrupted
        from cellctl.runtime.plan_worker import PlanRequest

        job = self.job
        assert job is not None
        self._checkpoint()
        self.set_status(JobStatus.PLANNING)
        config = self.ctx.config
        captures = list(captures)
        if job.prompts is not None and len(job.prompts) == len(captures):
            prompts = list(job.prompts)
        else:
            prompts = list(job.spec.prompts) if job.spec.prompts else [config.camera.prompt] * len(captures)
        # a live scan may ask for further views of what it did not see well; captures given as
        # files are planned from as they are
        views = "propose" if not job.spec.captures and config.perception.max_extra_views > 0 else "off"
        machine, shutdown = self.ctx.machine, self.ctx.shutdown
        going = lambda: not shutdown.is_set() and machine.state not in (
            State.STOPPING, State.STOPPED, State.ABORTING, State.ABORTED)
        while True:
            req = PlanRequest(captures=list(captures), config=config, prompts=prompts, out_dir=str(self.job_dir()),
                              title=f"Plan for job {job.spec.name} ({job.id})", keepouts=list(job.keepouts),
                              views=views)
            try:
                result = self.planner.run(req, going)
                if result.plan is None:  # the part is not seen well enough: take the views that see it
                    _log.info("further views wanted", job=job.id, views=len(result.views))
                    added = self.timed(Phase.SCAN, lambda: self._further_views(result.views))
                    captures += [c for c, _ in added]
                    prompts += [p for _, p in added]
                    job.captures, job.prompts = list(captures), list(prompts)
                    views = "final"  # one round: what is still unseen then is refused by name
                    self.phase(Phase.PLAN)
                    continue
                plan = apply_reach(result.plan, result.surface, PlanParams.from_config(config),
                                   self.ctx.devices.robot.check_reachable)
                if plan is not result.plan:
                    plan.save(Path(result.files["plan"]))
            except PlanningInterrupted:
                raise Interrupted("planning interrupted") from None
            except (PlanError, CaptureError) as exc:
                self.refuse(str(exc))
            break
        job.surface = result.surface
        self.store_plan(plan, result.files)
        _log.info("plan stored", job=job.id, tiles=len(plan.tiles), seconds=round(result.seconds, 2))

    # --- what a calibration run asks of the job ------------------------------------------------------------
    def offer_run(self, job: JobRun, run: dict, summary: str) -> None:
        """A calibration run's poses, listed for the operator's approval before the robot moves."""
        import json

        folder = self.job_dir()
        folder.mkdir(parents=True, exist_ok=True)
        path = folder / "calibration-run.json"
        path.write_text(json.dumps(run, indent=1))
        job.run = run
        job.plan_files = {"run": str(path)}
        self.ctx.journal.event(job.id, Event.CALIBRATION, f"{summary}: waiting for approval", run, durable=True)
        self.set_status(JobStatus.AWAITING_APPROVAL)
        self.ctx.emit("plan", {"job": job.id, "run": run, "files": job.plan_files})

    def store_run_plan(self, plan: Plan, summary: str) -> None:
        """A calibration run that fires (the laser's marks): its marks are the plan's tiles."""
        from cellctl.planning.outputs import write_plan_files

        job = self.job
        assert job is not None
        files = write_plan_files(plan, self.job_dir(), self.ctx.config, title=f"{summary} ({job.id})")
        job.run = {"kind": "laser", "marks": len(plan.tiles)}
        self.store_plan(plan, {k: str(v) for k, v in files.items()})
        self.ctx.journal.event(job.id, Event.CALIBRATION, f"{summary}: waiting for approval",
                               {"marks": [t.id for t in plan.tiles]}, durable=True)

    def await_approval_of_run(self, job: JobRun) -> None:
        if not job.approved:
            self.timed(Phase.APPROVAL, self.await_approval)

    def ask_reregister(self, operator: str) -> str:
        job = self.job
        if job is None or job.plan is None or job.spec.kind != JobKind.STRIP:
            raise CommandRefused("Reregister refused: no job with a plan is loaded", Refusal.NO_JOB)
        if job.phase == Phase.COMPLETE:
            raise CommandRefused("Reregister refused: the job is complete", Refusal.STATE)
        job.reregister = True
        self.ctx.journal.event(job.id, Event.NOTE, f"{operator}: rescan and re-register the part before the next tile",
                               {"operator": operator}, durable=True)
        return "the part is rescanned and registered before the next tile"

    def _reregister(self) -> None:
        """The part was re-clamped or bumped: rescan with the job's views, register the new scan to
        the job's plan and move the tiles not yet done with it (done ones stay as they were)."""
        from cellctl.core.errors import CellError
        from cellctl.runtime.plan_worker import Interrupted as PlanningInterrupted
        from cellctl.runtime.plan_worker import ReregisterRequest

        job = self.job
        assert job is not None and job.plan is not None
        captures = self._scan()
        self._checkpoint()
        done = frozenset((t.tile_id, t.pass_) for t in job.ledger.tiles() if t.state in (TileState.DONE, TileState.SKIPPED))
        prompts = list(job.spec.prompts) if job.spec.prompts else [self.ctx.config.camera.prompt] * len(captures)
        req = ReregisterRequest(captures=list(captures), config=self.ctx.config, prompts=prompts, plan=job.plan, done=done)
        machine, shutdown = self.ctx.machine, self.ctx.shutdown
        going = lambda: not shutdown.is_set() and machine.state not in (
            State.STOPPING, State.STOPPED, State.ABORTING, State.ABORTED)
        try:
            moved, reg, surface = self.planner.run(req, going)
        except PlanningInterrupted:
            raise Interrupted("re-registration interrupted") from None
        except CellError as exc:
            raise Fault(Cause.REGISTRATION, str(exc)) from None
        for number, t in moved.numbered():
            if (t.id, t.pass_) in done:
                continue
            why = self.ctx.devices.robot.check_reachable(t.pose)
            if why:
                raise Fault(Cause.REGISTRATION, f"re-registration: tile #{number} ({t.id}) is unreachable where the "
                                                f"part now lies: {why}")
        job.plan, job.surface, job.reregister, job.captures = moved, surface, False, list(captures)
        figures = reg.journal()
        self.ctx.journal.update_plan(job.id, moved.to_json(), f"part re-registered: moved {figures['moved_m'] * 1000:.1f} mm, "
                                     f"turned {figures['turned_deg']:.2f} deg; {len(moved.tiles) - len(done)} tiles moved",
                                     {"reregistration": figures})
        self.ctx.emit("plan", {"job": job.id, "plan": moved.to_json(), "files": job.plan_files})

    def job_dir(self) -> Path:
        assert self.job is not None
        return self.out_dir if self.flat_out else self.out_dir / self.job.id

    def await_approval(self) -> None:
        job = self.job
        assert job is not None
        if self.ctx.config.plan.approval == "auto":
            job.approved = True
            self.ctx.journal.event(job.id, Event.PLAN, "plan approved automatically (plan.approval = auto)",
                                   durable=True)
        while not job.approved and not job.replan:
            self._checkpoint()
            if job.rejected:
                self.set_status(JobStatus.REJECTED, f"plan rejected: {job.rejected}")
                job.phase = Phase.REJECTED
                quiet(self.ctx.machine.command, Command.STOP)
                raise Interrupted("rejected")
            self.ctx.wait_change(0.2)
        if job.approved:
            self.set_status(JobStatus.RUNNING)

    # --- operator edits of a plan waiting for approval ----------------------------------------------------
    def _editable(self, what: str, revision: int | None = None) -> JobRun:
        job = self.job
        if job is None or job.phase != Phase.APPROVAL or (job.plan is None and job.run is None):
            raise CommandRefused(f"{what} refused: no plan is waiting for approval", Refusal.STATE)
        if job.spec.kind != JobKind.STRIP and what not in ("Approve", "Reject"):
            raise CommandRefused(f"{what} refused: a {job.spec.kind} run is approved or rejected as planned",
                                 Refusal.STATE)
        if revision is not None and revision != job.revision:
            raise CommandRefused(f"{what} refused: the plan changed since revision {revision} (it is at revision "
                                 f"{job.revision}): look at it again", Refusal.STATE)
        return job

    def approve(self, approve: bool, reason: str | None, revision: int | None) -> str:
        what = "Approve" if approve else "Reject"
        job = self._editable(what, revision)
        if job.replan:
            raise CommandRefused(f"{what} refused: the plan is being made again ({job.replan})", Refusal.STATE)
        with self.ctx.cv:
            if approve:
                job.approved = True
            else:
                job.rejected = reason or "rejected by the operator"
            self.ctx.cv.notify_all()
        return f"plan revision {job.revision} {'approved' if approve else 'rejected'}"

    def exclude(self, numbers: list[int], operator: str, revision: int | None) -> str:
        """Leave tiles out of the plan waiting for approval (every pass of each); the plan, its
        picture and its tile numbers are made again, as a new revision."""
        from cellctl.planning.outputs import write_plan_files
        from cellctl.planning.planner import PlanParams, drop_tiles

        job = self._editable("Exclude", revision)
        tiles, first = job.plan.tiles, job.plan.first_number
        bad = [n for n in numbers if not first <= n < first + len(tiles)]
        if bad:
            raise CommandRefused(f"Exclude refused: the plan has no tile #{bad[0]} (#{first}..#{first + len(tiles) - 1})",
                                 Refusal.NOT_FOUND)
        ids = {job.plan.tile(n).id for n in numbers}
        if ids == {t.id for t in tiles}:
            raise CommandRefused("Exclude refused: that would leave no tile (reject the plan instead)", Refusal.INVALID)
        plan = drop_tiles(job.plan, job.surface, PlanParams.from_config(self.ctx.config),
                          {i: f"excluded by {operator}" for i in ids})
        files = write_plan_files(plan, self.job_dir(), self.ctx.config,
                                 title=f"Plan for job {job.spec.name} ({job.id}), revision {job.revision + 1}")
        self.store_plan(plan, {**job.plan_files, **{k: str(v) for k, v in files.items()}})
        labels = ", ".join(f"#{n} ({job.plan.tile(n).id})" for n in sorted(set(numbers)))
        self.ctx.journal.event(job.id, Event.PLAN_EDIT, f"{operator}: tiles {labels} excluded; plan revision {job.revision}",
                               {"operator": operator, "excluded": sorted(ids), "revision": job.revision}, durable=True)
        return f"{len(ids)} tile(s) excluded: plan revision {job.revision}, {len(plan.tiles)} tiles to fire"

    def edit_keepouts(self, add: list[dict], remove: list[int], operator: str) -> str:
        from cellctl.planning.keepout import parse_keepouts

        job = self._editable("Keepout")
        if job.spec.plan is not None:
            raise CommandRefused("Keepout refused: a plan file is executed as it was made (plan it again with "
                                 "cellctl plan --keepout)", Refusal.STATE)
        bad = [i for i in remove if not 0 <= i < len(job.keepouts)]
        if bad:
            raise CommandRefused(f"Keepout refused: the job has no keep-out zone {bad[0]} "
                                 f"({len(job.keepouts)} zone(s), from 0)", Refusal.NOT_FOUND)
        zones = [z for i, z in enumerate(job.keepouts) if i not in set(remove)] + list(add)
        try:
            parse_keepouts(zones, "keepouts")
        except PlanError as exc:
            raise CommandRefused(f"Keepout refused: {exc}", Refusal.INVALID) from None
        job.keepouts = zones
        self.ctx.journal.event(job.id, Event.PLAN_EDIT, f"{operator}: {len(add)} keep-out zone(s) added, "
                               f"{len(remove)} removed; planning again",
                               {"operator": operator, "add": add, "remove": remove, "keepouts": zones}, durable=True)
        self.request_replan(f"keep-out zones edited by {operator}")
        return f"keep-out zones now {len(zones)}: planning again"

    def request_replan(self, why: str) -> str:
        job = self._editable("Replan")
        if job.spec.plan is not None:
            raise CommandRefused("Replan refused: a plan file is executed as it was made", Refusal.STATE)
        with self.ctx.cv:
            job.replan = why
            self.ctx.cv.notify_all()
        return "planning again"

    # --- what is said of it ---------------------------------------------------------------------------------
    def progress(self) -> dict:
        job, state = self.job, self.ctx.machine.state
        if job is None:
            return {"job": None, "phase": Phase.IDLE, "state": state.label}
        counts = job.ledger.counts()
        total = sum(counts.values())
        done = counts.get(TileState.DONE, 0) + counts.get(TileState.SKIPPED, 0)
        recent = job.tile_seconds[-50:]
        laser = self.ctx.config.laser
        per_tile = float(np.median(recent)) if recent else self.ctx.clock.real(laser.tile_time + 0.5)
        out = {
            "job": job.id, "name": job.spec.name, "phase": job.phase, "state": state.label,
            "tile": done, "tiles": total, "in_doubt": counts.get(TileState.IN_DOUBT, 0), "counts": counts,
            "eta_s": round((total - done) * per_tile, 1),
        }
        if job.stack is not None:  # which layer, which pass over it (1: the first; more: rework)
            k, p = self.layers.position(job.plan)
            names = self.layers.layer_names(job.stack)
            out.update({"stack": job.stack, "layer": names[min(k, len(names) - 1)], "layer_index": k,
                        "layers": len(names), "pass": p, "recipe": job.recipe.id if job.recipe is not None else None})
        return out

    def report(self, faults: list[dict] | None = None) -> dict:
        job = self.job
        if job is None:
            return {}
        counts = job.ledger.counts()
        return {
            "job": job.id, "name": job.spec.name, "cell": self.ctx.config.cell.id, "state": self.ctx.machine.state.label,
            "tiles": counts, "tiles_planned": sum(counts.values()),
            "phase_seconds": {k: round(v, 3) for k, v in job.phase_times.items()},
            "faults": [r.public() for r in self.ctx.safety.records] if faults is None else faults,
            "plan_metrics": job.plan.metrics if job.plan else None,
            "plan_files": job.plan_files,
            "time": self._time_report(job),
            **({"stack": job.stack, "layers": self._layer_report(job)} if job.stack is not None else {}),
        }

    def _time_report(self, job: JobRun) -> dict:
        """Laser-on and whole-job time, per square metre of part: what a shop quotes a job by. In a
        simulated cell the clock runs ``clock_scale`` real seconds per second; the ``sim_`` figures
        are in the simulated cell's own seconds."""
        area = (job.plan.metrics.get("part_area_m2") if job.plan else None) or None
        job_s = time.monotonic() - job.started if job.started is not None else None
        out: dict[str, Any] = {"laser_on_s": round(job.laser_on_s, 3), "job_s": round(job_s, 3) if job_s else None,
                               "part_area_m2": area}
        if area:
            out["laser_on_s_per_m2"] = round(job.laser_on_s / area, 2)
            out["job_s_per_m2"] = round(job_s / area, 2) if job_s else None
        scale = self.ctx.clock.real(1.0)
        if scale != 1.0:
            out["clock_scale"] = scale
            if scale > 0 and area:
                out["sim_laser_on_s_per_m2"] = round(job.laser_on_s / scale / area, 1)
        return out

    def _layer_report(self, job: JobRun) -> list[dict]:
        """Per layer: its passes (recipe, tiles, area rastered, what was left after each) and the
        residue at the end, which the last pass's inspection mapped (residue.png beside it)."""
        out: dict[str, dict] = {}
        for rec in job.passes:
            layer = out.setdefault(rec["layer"], {"layer": rec["layer"], "passes": []})
            keep = ("pass", "recipe", "tiles", "rastered_area_m2", "inspected", "residue_area_m2", "residue_fraction",
                    "residue_regions", "rework_area_m2", "final", "rework", "files")
            layer["passes"].append({k: rec[k] for k in keep if k in rec})
            if rec.get("final") or not rec.get("inspected", True):
                layer["left_m2"] = rec.get("residue_area_m2")
                layer["residue_map"] = (rec.get("files") or {}).get("residue")
        return list(out.values())
