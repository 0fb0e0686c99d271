"""The part's quality record, built from the journal alone: who did what to which part with which
process, tile by tile, and how it came out; it ends with the head of the journal's hash chain.

``build_record`` is pure (journal rows in, a JSON-able dict out), so whatever a later cellctl
writes into the history (a recipe id, a read-back, a measured standoff, an inspection result per
pass) appears in the record as soon as it is in the journal, under the key it was written with.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Any

SCHEMA = "cellctl.record/1"
SOFTWARE_KIND = "software"  # history entry the daemon writes at start: version, config hash, calibration
END_STATUSES = ("complete", "stopped", "aborted", "rejected")
# tile event keys that are bookkeeping, not measurements
_TILE_BOOKKEEPING = {"seq", "state"}
# keys of a pass-level measurement (an inspection after a pass, say)
PASS_KEYS = ("remaining_paint", "remaining_paint_fraction", "remaining_paint_m2", "rework", "rework_tiles",
             "coverage", "inspection")
_CORE_KINDS = {"tile", "command", "state", "job", "phase", "plan", "fault", "scan", "note", "stop", "chain",
               SOFTWARE_KIND}


@dataclass(frozen=True)
class JournalRows:
    """What the record is built from, as the journal stores it.

    ``job``: the jobs row (id, cell_id, name, created, updated, status, spec, plan); ``tiles``: the
    tiles rows (seq, tile_id, pass, state, fired, updated); ``events``: the job's history entries
    (id, ts, kind, message, data, hash); ``software``: the journal's software entries (id, ts, data);
    ``chain_head``: (id, hash) of the journal's last entry when the record was made."""

    job: dict[str, Any]
    tiles: list[dict[str, Any]]
    events: list[dict[str, Any]]
    software: list[dict[str, Any]] = field(default_factory=list)
    chain_head: tuple[int, str] | None = None


def _data(e: dict) -> dict:
    d = e.get("data")
    if isinstance(d, str):
        try:
            d = json.loads(d)
        except json.JSONDecodeError:
            return {"text": d}
    return d if isinstance(d, dict) else {}


def _r(x: float | None, nd: int = 3) -> float | None:
    return None if x is None else round(float(x), nd)


def build_record(rows: JournalRows) -> dict[str, Any]:
    job = rows.job
    spec = job.get("spec") or {}
    plan = job.get("plan") or {}
    plan_tiles = plan.get("tiles", []) if isinstance(plan, dict) else []
    events = sorted(rows.events, key=lambda e: e["id"])

    # --- tiles: one entry per (tile, pass), in execution order ---------------------------------
    tiles: dict[int, dict[str, Any]] = {}
    # the journal's tile number: the plan's `number` where its tiles carry one, else the index
    by_seq = {(t["number"] if isinstance(t.get("number"), int) else i): t
              for i, t in enumerate(plan_tiles) if isinstance(t, dict)}
    for t in sorted(rows.tiles, key=lambda t: t["seq"]):
        seq = t["seq"]
        pt = by_seq.get(seq, {})
        tiles[seq] = {"seq": seq, "id": t["tile_id"], "pass": t["pass"], "state": t["state"], "fired": t["fired"],
                      "area_m2": pt.get("area"), "focus_error_m": pt.get("focus_error"),
                      **{k: pt[k] for k in ("number", "recipe", "recipe_id", "layer") if k in pt},
                      "firing_at": [], "done_at": None, "laser_on_s": 0.0, "interrupted_s": 0.0,
                      "faults": [], "decisions": [], "measurements": []}
    firing_since: dict[int, float] = {}

    commands, decisions, faults, recipes = [], [], [], []
    passes_extra: dict[int, dict[str, Any]] = {}
    started = ended = None
    plan_sha = None
    last_hash = None
    for e in events:
        d = _data(e)
        kind, ts = e["kind"], float(e["ts"])
        last_hash = e.get("hash") or last_hash
        if kind == "tile" and isinstance(d.get("seq"), int) and d["seq"] in tiles:
            t = tiles[d["seq"]]
            state = d.get("state")
            if state == "firing":
                firing_since[t["seq"]] = ts
                t["firing_at"].append(round(ts, 3))
            elif t["seq"] in firing_since:
                dt = ts - firing_since.pop(t["seq"])
                if state == "done":
                    t["laser_on_s"] += dt
                else:  # cut short: in doubt, or taken back before emission (planned)
                    t["interrupted_s"] += dt
            if state == "done":
                t["done_at"] = round(ts, 3)
            extra = {k: v for k, v in d.items() if k not in _TILE_BOOKKEEPING}
            if extra:
                t["measurements"].append({"ts": round(ts, 3), "state": state, **extra})
                for k, v in extra.items():
                    t[k] = v  # the latest value of each, at the top level (recipe_id, standoff_m, ...)
        elif kind == "command":
            c = {"ts": round(ts, 3), "operator": d.get("operator"), "command": d.get("command"),
                 "args": d.get("args") or {}, "ok": d.get("ok"), "message": d.get("message")}
            commands.append(c)
            if c["command"] == "decide" and c["ok"]:
                seq = c["args"].get("tile")
                dec = {"ts": c["ts"], "operator": c["operator"], "tile": seq, "decision": c["args"].get("decision")}
                decisions.append(dec)
                if seq in tiles:
                    tiles[seq]["decisions"].append(dec)
        elif kind == "fault":
            f = {"ts": round(ts, 3), **{k: d.get(k) for k in ("cause", "detail", "reaction", "state_before",
                                                               "state_after", "tile")}}
            for k in ("to_emission_off_s", "to_robot_stop_s"):
                if d.get(k) is not None:
                    f[k] = _r(d[k], 4)
            faults.append(f)
            if isinstance(f["tile"], int) and f["tile"] in tiles:
                tiles[f["tile"]]["faults"].append(f)
        elif kind == "job":
            status = d.get("status")
            if status == "running" and started is None:
                started = ts
            if status in END_STATUSES:
                ended = ts
        elif kind == "plan" and "plan_sha256" in d:
            plan_sha = d["plan_sha256"]
        ref = d.get("tile", d.get("seq"))
        if kind not in _CORE_KINDS and isinstance(ref, int) and not isinstance(ref, bool) and ref in tiles:
            # a measurement of its own kind for one tile (e.g. kind standoff, {"tile": 12, "error_m": ...})
            extra = {k: v for k, v in d.items() if k not in ("tile", "seq")}
            tiles[ref]["measurements"].append({"ts": round(ts, 3), "kind": kind, **extra})
            tiles[ref][kind] = extra  # the latest, under its kind
        if kind == "recipe" or ("recipe" in d and "layer" in d) or ("recipe_id" in d and "layer" in d):
            recipes.append({"ts": round(ts, 3), **{k: v for k, v in d.items() if k not in ("seq", "state")}})
        if isinstance(d.get("pass"), int) and kind not in _CORE_KINDS:
            entry = passes_extra.setdefault(d["pass"], {})
            entry.update({k: v for k, v in d.items() if k != "pass"})
            entry.setdefault("recorded", []).append({"ts": round(ts, 3), "kind": kind, "message": e.get("message")})

    for t in tiles.values():
        t["laser_on_s"] = _r(t["laser_on_s"])
        t["interrupted_s"] = _r(t["interrupted_s"])

    # --- passes and totals ----------------------------------------------------------------------
    passes = []
    for p in sorted({t["pass"] for t in tiles.values()} | set(passes_extra)):
        ts_ = [t for t in tiles.values() if t["pass"] == p]
        done = [t for t in ts_ if t["state"] == "done"]
        passes.append({"pass": p, "tiles": len(ts_), "done": len(done),
                       "skipped": sum(t["state"] == "skipped" for t in ts_),
                       "in_doubt": sum(t["state"] == "in_doubt" for t in ts_),
                       "area_m2": _r(sum(t["area_m2"] or 0.0 for t in done), 6),
                       "laser_on_s": _r(sum(t["laser_on_s"] for t in ts_)),
                       **passes_extra.get(p, {})})
    by_id: dict[str, list[dict]] = {}
    for t in tiles.values():
        by_id.setdefault(t["id"], []).append(t)
    stripped_tiles = [ts_[0] for ts_ in by_id.values() if all(t["state"] == "done" for t in ts_)]
    treated = sum(t["area_m2"] or 0.0 for t in stripped_tiles)
    stripped = treated * _overlap_factor(plan, [t["seq"] for t in stripped_tiles]) if treated else 0.0
    laser_on = sum(t["laser_on_s"] for t in tiles.values())
    job_s = (ended - started) if started is not None and ended is not None else None
    counts: dict[str, int] = {}
    for t in tiles.values():
        counts[t["state"]] = counts.get(t["state"], 0) + 1
    totals = {
        "tiles": len(tiles), "tile_states": counts,
        "laser_on_s": _r(laser_on), "area_stripped_m2": _r(stripped, 6), "area_treated_m2": _r(treated, 6),
        "laser_s_per_m2": _r(laser_on / stripped, 1) if stripped > 0 else None,
        "job_s": _r(job_s), "job_s_per_m2": _r(job_s / stripped, 1) if stripped > 0 and job_s is not None else None,
    }

    # --- context: software and config in effect during the job -----------------------------------
    first_id = events[0]["id"] if events else 0
    last_id = events[-1]["id"] if events else 0
    software = sorted(rows.software, key=lambda s: s["id"])
    before = [s for s in software if s["id"] < first_id]
    during = [s for s in software if first_id <= s["id"] <= last_id]
    in_effect = ([before[-1]] if before else []) + during
    sw = [{"ts": round(float(s["ts"]), 3), **_data(s)} for s in in_effect]
    calibration = sorted({s["calibration_id"] for s in sw if s.get("calibration_id")})

    operators = sorted({c["operator"] for c in commands if c["operator"]})
    record: dict[str, Any] = {
        "schema": SCHEMA,
        "job": {"id": job["id"], "name": job.get("name"), "status": job.get("status"),
                "work_order": spec.get("work_order"), "part_serial": spec.get("part_serial"),
                "notes": spec.get("notes"), "created": _r(job.get("created")), "started": _r(started),
                "ended": _r(ended), "spec": spec},
        "cell": {"id": job.get("cell_id")},
        "software": sw,
        "calibration_ids": calibration,
        "operators": operators,
        "commands": commands,
        "decisions": decisions,
        "recipes": recipes,
        "plan": {"sha256": plan_sha, "tiles": len(plan_tiles),
                 "passes": max((t.get("pass", 1) for t in plan_tiles if isinstance(t, dict)), default=0),
                 "tile_size_m": (plan.get("laser") or {}).get("tile_size") if isinstance(plan, dict) else None,
                 "metrics": plan.get("metrics") if isinstance(plan, dict) else None,
                 "rejected": plan.get("rejected", []) if isinstance(plan, dict) else []},
        "tiles": list(tiles.values()),
        "passes": passes,
        "faults": faults,
        "totals": totals,
    }
    record["chain"] = {  # last, so the record ends with the chain's head
        "job_last_entry": last_id or None, "job_last_hash": last_hash,
        "head_entry": rows.chain_head[0] if rows.chain_head else None,
        "head_hash": rows.chain_head[1] if rows.chain_head else None,
    }
    return record


def _overlap_factor(plan: Any, seqs: list[int]) -> float:
    """Union over sum of the tiles' footprints as the laser sees them: neighbouring tiles overlap,
    so the area stripped is less than the sum of the areas the tiles ablate (1.0 without a plan)."""
    if not isinstance(plan, dict) or not plan.get("tiles") or not seqs:
        return 1.0
    from shapely.geometry import Polygon
    from shapely.ops import unary_union

    from cellctl.planning.planview import plan_view

    shapes = {t["seq"]: Polygon(t["clip"] or t["poly"]) for t in plan_view(plan)["tiles"]}
    polys = [shapes[s].buffer(0) for s in seqs if s in shapes]
    total = sum(p.area for p in polys)
    return float(unary_union(polys).area / total) if total > 0 else 1.0
