"""Coating layers, each with its recipe, and the inspect-and-rework loop (docs/inspection.md).

A job with a coating stack strips its layers top first. Before a pass's tiles fire, the layer's
recipe is written to the laser source and the scan head and read back: a read-back that differs
means no arming (cause ``recipe_mismatch``), and every tile's firing record carries the recipe id
and the read-back. After each pass the cell rescans with the job's views; the planner worker judges
every point of the part by colour and plans a rework over what is left plus the margin, which the
operator approves as the first plan. Its tiles go on from the job's last tile number, so a number
names one tile in a job. A layer ends clean, or with ``inspect.max_rework_passes`` used up and its
residue reported; the next layer's first pass is then planned over where it is exposed.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any

import structlog

from cellctl.core.errors import CellError, CommandRefused, RecipeMismatch
from cellctl.core.vocab import Cause, Event, Phase, Refusal, State

_log = structlog.get_logger(__name__)


class LayerSteps:
    """What a job with a stack does around each pass's tiles; the job runner calls it."""

    def __init__(self, runner) -> None:
        self.runner = runner
        self.ctx = runner.ctx

    # --- which stack, which layer ---------------------------------------------------------------------
    def stack_for(self, spec) -> str | None:
        """The job's stack (its own, else ``process.stack``); a name the config lacks is refused."""
        config = self.ctx.config
        name = spec.stack or config.process.stack
        if name is None:
            return None
        if name not in config.stacks:
            known = ", ".join(sorted(config.stacks)) or "none"
            raise CommandRefused(f"Load refused: job.stack: no coating stack named {name!r} (stacks: {known})",
                                 Refusal.INVALID)
        return name

    @staticmethod
    def position(plan) -> tuple[int, int]:
        """(layer index, pass over it) of the plan now firing: a first plan is layer 0, pass 1."""
        meta = plan.meta if plan is not None else {}
        return int(meta.get("layer_index", 0)), int(meta.get("pass", 1))

    def layer_names(self, stack: str) -> list[str]:
        return [layer.name for layer in self.ctx.config.stacks[stack].layers]

    # --- the recipe on the devices ----------------------------------------------------------------------
    def write_recipe(self, job) -> None:
        """The layer's recipe onto the source and the scan head, read back; before every pass's tiles
        (and after a restart), so what fires is what the journal says fired."""
        k, p = self.position(job.plan)
        recipe = self.ctx.config.stack_recipes(job.stack)[k]
        d = self.ctx.devices
        try:
            source = d.laser_source.write_recipe(recipe)
            head = d.laser.write_recipe(recipe)
        except RecipeMismatch as exc:
            job.recipe = job.readback = None
            self.ctx.journal.event(job.id, Event.RECIPE, f"recipe {recipe.id} refused: {exc}",
                                   {"recipe": recipe.id, "field": exc.field, "written": exc.written,
                                    "read_back": exc.read_back}, durable=True)
            from cellctl.runtime.supervisor.reporting import Fault

            raise Fault(Cause.RECIPE_MISMATCH, str(exc)) from None
        job.recipe = recipe
        job.readback = {"laser_source": dict(source.values), "laser": dict(head.values)}
        layer = self.layer_names(job.stack)[k]
        self.ctx.journal.event(job.id, Event.RECIPE, f"recipe {recipe.id} written for {layer}, pass {p}, and read back",
                               {"recipe": recipe.id, "layer": layer, "pass": p, "readback": job.readback}, durable=True)
        _log.info("recipe written", job=job.id, recipe=recipe.id, layer=layer, pass_=p)

    # --- after a pass ---------------------------------------------------------------------------------
    def next_pass(self, job) -> bool:
        """Inspect after the pass just fired and put the next pass's plan up for approval; True once
        it is approved (its tiles then fire), False when the stack is stripped (or its passes used up)."""
        from cellctl.planning.planner import PlanParams, apply_reach

        runner, config = self.runner, self.ctx.config
        names = self.layer_names(job.stack)
        k, p = self.position(job.plan)
        fired_tiles = len(job.plan.tiles)
        fired_area = job.plan.metrics.get("ablated_area_m2")
        recipe = job.recipe.id if job.recipe is not None else None
        if not config.inspect.enabled:  # one pass over the whole part per layer, nothing looked at
            self._record(job, {"layer": names[k], "layer_index": k, "pass": p, "recipe": recipe,
                               "tiles": fired_tiles, "rastered_area_m2": fired_area, "inspected": False})
            if k + 1 >= len(names):
                return False
            from cellctl.planning.outputs import write_plan_files

            first = self._next_number(job)
            plan = replace(job.plan, meta={**job.plan.meta, "layer": names[k + 1], "layer_index": k + 1, "pass": 1,
                                           "first_number": first})
            # its own picture: the operator approves the tiles by the numbers they will fire as
            folder = runner.job_dir() / f"layer{k + 2}-{names[k + 1]}-pass1"
            files = write_plan_files(plan, folder, config, title=f"Job {job.spec.name} ({job.id}): {names[k + 1]}, pass 1")
            return self._offer(job, plan, {key: str(path) for key, path in files.items()})
        captures = runner.timed(Phase.INSPECT, lambda: runner.scan_views())
        pass_ = p
        while True:
            out = runner.timed(Phase.INSPECT, lambda: self._inspect(job, captures, k, pass_))
            job.surface = out["surface"]
            summary = out["summary"]
            record = {"layer": names[k], "layer_index": k, "pass": pass_, "recipe": recipe if pass_ > 0 else None,
                      "tiles": fired_tiles if pass_ > 0 else 0, "rastered_area_m2": fired_area if pass_ > 0 else 0.0,
                      "inspected": True, "files": out["files"], **summary}
            self._record(job, record)
            if out["plan"] is not None:
                break
            if k + 1 >= len(names):
                return False
            k, pass_ = k + 1, 0  # the next layer's first pass, planned over where it is exposed now
        plan = apply_reach(out["plan"], job.surface, PlanParams.from_config(config), self.ctx.devices.robot.check_reachable)
        if plan is not out["plan"]:
            plan.save(Path(out["files"]["plan"]))
        return self._offer(job, plan, out["files"])

    def _next_number(self, job) -> int:
        return max((t.seq for t in job.ledger.tiles()), default=0) + 1

    def _inspect(self, job, captures, layer: int, pass_: int) -> dict[str, Any]:
        from cellctl.runtime.plan_worker import InspectRequest
        from cellctl.runtime.plan_worker import Interrupted as PlanningInterrupted
        from cellctl.runtime.supervisor.reporting import Fault, Interrupted

        config = self.ctx.config
        name = self.layer_names(job.stack)[layer]
        prompts = list(job.spec.prompts) if job.spec.prompts else [config.camera.prompt] * len(captures)
        folder = self.runner.job_dir() / f"layer{layer + 1}-{name}-pass{pass_ + 1}"
        req = InspectRequest(captures=list(captures), config=config, prompts=prompts, stack=job.stack, layer=layer,
                             pass_=pass_, fired=job.plan, first_number=self._next_number(job), out_dir=str(folder),
                             title=f"Job {job.spec.name} ({job.id}): {name}, pass {pass_ + 1}",
                             surface=job.surface, before=list(job.first_scan or []))
        machine, shutdown = self.ctx.machine, self.ctx.shutdown
        going = lambda: not shutdown.is_set() and machine.state not in (
            State.STOPPING, State.STOPPED, State.ABORTING, State.ABORTED)
        try:
            return self.runner.planner.run(req, going)
        except PlanningInterrupted:
            raise Interrupted("inspection interrupted") from None
        except CellError as exc:  # the part could not be judged: the operator looks before anything fires
            raise Fault(Cause.INSPECTION, f"inspection after {name} pass {pass_}: {exc}") from None

    def _record(self, job, record: dict[str, Any]) -> None:
        job.passes.append(record)
        left = record.get("residue_area_m2")
        what = (f"{record['layer']} pass {record['pass']}: " +
                (f"{left * 1e4:.2f} cm2 of it or above left" if left is not None else "not inspected"))
        self.ctx.journal.event(job.id, Event.INSPECTION, what, record, durable=True)
        self.ctx.emit("event", {"kind": Event.INSPECTION, "job": job.id, "message": what,
                                "layer": record["layer"], "pass": record["pass"]})

    def _offer(self, job, plan, files: dict[str, str]) -> bool:
        """The next pass's plan, stored (numbered on from the job's tiles) and approved like the first."""
        runner = self.runner
        job.approved = False
        runner.store_plan(plan, files)
        while not job.approved:
            runner.timed(Phase.APPROVAL, runner.await_approval)
            job.replan = None  # a rework plan is approved, edited by exclusion, or rejected as inspected
        return True

    def passes_from_journal(self, job) -> list[dict[str, Any]]:
        """After a restart: what the journal kept of the job's passes."""
        return [dict(e.data) for e in self.ctx.journal.events(job.id) if e.kind == Event.INSPECTION and e.data]
