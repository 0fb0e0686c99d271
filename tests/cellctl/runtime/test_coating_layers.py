"""Coating layers in the supervisor: a recipe per layer written and read back before its tiles,
an inspection after each pass, rework plans numbered on from the job's tiles, a report per layer."""

from __future__ import annotations

import pytest

from cellctl.core.vocab import Event, State
from cellctl.sim.cell import run_job

LAYERED = ['sim.scene="layered_panel"', 'process.stack="aero_keep_conversion"']


def _firings(journal, job_id):
    return [e.data for e in journal.events(job_id) if e.kind == Event.TILE and e.data and e.data.get("state") == "firing"]


def test_a_layered_job_strips_each_layer_and_reworks_what_is_left(sim_cell):
    with sim_cell(*LAYERED, "camera.width=640", "camera.height=480") as cell:
        final = run_job(cell, timeout=300)
        assert final == State.COMPLETE, cell.supervisor.report()
        job = cell.supervisor.job
        report = cell.supervisor.report()
        layers = report["layers"]
        assert [x["layer"] for x in layers] == ["topcoat", "primer"]
        for layer in layers:
            passes = [p for p in layer["passes"] if p["pass"] >= 1]
            assert passes[0]["tiles"] > 0 and passes[-1]["final"], layer
            assert all(p["pass"] == i for i, p in enumerate(passes, start=1))
            assert layer["left_m2"] is not None and layer["left_m2"] < 0.01 * 0.06  # under 1 % of the part
        # every tile fired once, with the recipe of its layer and what the devices read back of it
        tiles = cell.journal.tiles(job.id)
        assert [t.seq for t in tiles] == list(range(1, len(tiles) + 1)) and all(t.state == "done" for t in tiles)
        fired = _firings(cell.journal, job.id)
        assert sorted(f["seq"] for f in fired) == [t.seq for t in tiles]
        recipes = {f["recipe_id"] for f in fired}
        assert recipes == {"topcoat_std@1", "primer_std@1"}
        assert all(f["readback"]["laser_source"]["power"] > 0 for f in fired)
        # rework plans are numbered on from the tiles before them, as the journal numbers them
        first_plan = sum(p["tiles"] for p in layers[0]["passes"][:1])
        assert len(tiles) > first_plan
        # against the simulated paint's truth: the two layers are gone where the part is
        coating = cell.world().coating
        top = coating.top_layer()
        assert coating.area_where((top >= 0) & (top < 2)) < 0.01 * coating.part_area()


def test_a_stack_the_config_lacks_is_refused_at_load_by_name(sim_cell):
    with sim_cell() as cell:
        sup = cell.supervisor
        sup.run_command("reset", {}, "anna")
        assert cell.wait(lambda s: s == State.IDLE, 10)
        r = sup.run_command("load", {"job": {"name": "flap", "stack": "nope"}}, "anna")
        assert not r["ok"] and r["error"].startswith("Load refused: job.stack: no coating stack named 'nope' (stacks: ")
        assert "aero_3layer" in r["error"]


def test_a_recipe_that_reads_back_wrong_never_arms(sim_cell):
    with sim_cell(*LAYERED) as cell:
        cell.world().inject("recipe_mismatch")
        final = run_job(cell, timeout=120)
        assert final == State.ABORTED
        job = cell.supervisor.job
        assert [f.cause for f in cell.supervisor.safety.records][:1] == ["recipe_mismatch"]
        assert _firings(cell.journal, job.id) == []
        assert not any(e.kind == Event.TILE and (e.data or {}).get("state") == "done" for e in cell.journal.events(job.id))
        refused = [e for e in cell.journal.events(job.id) if e.kind == Event.RECIPE]
        assert refused and "refused" in refused[-1].message and refused[-1].data["field"]


@pytest.mark.parametrize("enabled", [False])
def test_without_inspection_each_layer_gets_one_pass_over_the_whole_part(sim_cell, enabled):
    with sim_cell(*LAYERED, f"inspect.enabled={str(enabled).lower()}") as cell:
        assert run_job(cell, timeout=120) == State.COMPLETE
        job = cell.supervisor.job
        layers = cell.supervisor.report()["layers"]
        assert [(x["layer"], [p["pass"] for p in x["passes"]]) for x in layers] == [("topcoat", [1]), ("primer", [1])]
        tiles = cell.journal.tiles(job.id)
        n = layers[0]["passes"][0]["tiles"]
        assert len(tiles) == 2 * n
        # the second layer's plan has its own picture and plan file, numbered as its tiles fire
        from cellctl.planning.plan import load_plan

        second = load_plan(cell.out_dir / "layer2-primer-pass1" / "plan.json")
        assert [n for n, _ in second.numbered()] == list(range(n + 1, 2 * n + 1))
        assert (cell.out_dir / "layer2-primer-pass1" / "plan.png").stat().st_size > 0
        fired = {f["seq"]: f["recipe_id"] for f in _firings(cell.journal, job.id)}
        assert {fired[s] for s in range(1, n + 1)} == {"topcoat_std@1"}
        assert {fired[s] for s in range(n + 1, 2 * n + 1)} == {"primer_std@1"}
