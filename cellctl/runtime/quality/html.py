"""The quality record as one self-contained HTML page (no scripts, no external files) that a
browser prints to PDF: the part, the process, the plan drawn tile by tile in its final states,
every tile's times and measurements, faults, decisions, operators, and the chain's head."""

from __future__ import annotations

import base64
import html
import json
from datetime import UTC, datetime
from typing import Any

from cellctl.planning.planview import plan_view

STATE_COLOURS = {  # the web HMI uses the same (cellctl/webhmi/static/style.css)
    "planned": "#d0d7de", "moving": "#9ecbff", "settled": "#9ecbff", "firing": "#ff8c1a", "done": "#2da44e",
    "skipped": "#8c959f", "in_doubt": "#d4a72c", "rejected": "#cf222e",
}
_CSS = """
body { font: 11pt/1.35 system-ui, sans-serif; margin: 1.5cm; color: #1f2328; }
h1 { font-size: 17pt; margin: 0 0 .2em; }
h2 { font-size: 13pt; margin: 1.2em 0 .4em; border-bottom: 1px solid #999; }
table { border-collapse: collapse; width: 100%; font-size: 9pt; }
th, td { border: 1px solid #bbb; padding: 2px 5px; text-align: left; vertical-align: top; }
th { background: #eee; } td.n { text-align: right; font-variant-numeric: tabular-nums; }
.kv td:first-child { width: 28%; font-weight: 600; }
.mono { font-family: ui-monospace, monospace; font-size: 8.5pt; word-break: break-all; }
.plan { width: 100%; max-height: 16cm; border: 1px solid #bbb; } .legend span { display: inline-block; margin-right: 1em; }
.legend i { display: inline-block; width: 1em; height: 1em; vertical-align: middle; margin-right: .3em; border: 1px solid #555; }
.bad { color: #cf222e; font-weight: 600; } img.pic { max-width: 100%; }
@media print { body { margin: 0; } h2 { break-after: avoid; } tr, svg { break-inside: avoid; } }
"""


def _e(x: Any) -> str:
    if x is None:
        return ""
    if isinstance(x, float):
        return html.escape(f"{x:g}")
    if isinstance(x, (dict, list)):
        return html.escape(json.dumps(x, default=str))
    return html.escape(str(x))


def _t(ts: float | None) -> str:
    if ts is None:
        return ""
    return datetime.fromtimestamp(ts, UTC).strftime("%Y-%m-%d %H:%M:%S UTC")


def _pts(poly: list[list[float]]) -> str:
    return " ".join(f"{x:.2f},{y:.2f}" for x, y in poly)


def plan_svg(view: dict[str, Any], states: dict[int, str], pass_: int | None = None, css_class: str = "plan") -> str:
    """The plan as SVG: outline, holes, keep-out zones, tiles of one pass coloured by state, ids."""
    x0, y0, x1, y1 = view["bounds"]
    w, h = x1 - x0, y1 - y0
    out = [f'<svg class="{css_class}" xmlns="http://www.w3.org/2000/svg" viewBox="{x0:.1f} {y0:.1f} {w:.1f} {h:.1f}">']
    for ring in view["outline"]:
        out.append(f'<polygon points="{_pts(ring)}" fill="#eeeeee" stroke="#000" stroke-width="{w / 400:.2f}"/>')
    for ring in view["holes"]:
        out.append(f'<polygon points="{_pts(ring)}" fill="#fff" stroke="#000" stroke-width="{w / 600:.2f}"/>')
    tiles = [t for t in view["tiles"] if pass_ is None or t["pass"] == pass_]
    size = min((abs(t["poly"][1][0] - t["poly"][0][0]) + abs(t["poly"][1][1] - t["poly"][0][1]) for t in tiles),
               default=10.0)
    for t in tiles:
        state = states.get(t["seq"], "planned")
        fill = STATE_COLOURS.get(state, "#ffffff")
        shape = t["clip"] or t["poly"]
        out.append(f'<polygon points="{_pts(t["poly"])}" fill="none" stroke="#57606a" stroke-width="{w / 900:.2f}"/>')
        out.append(f'<polygon points="{_pts(shape)}" fill="{fill}" fill-opacity="0.8" stroke="none">'
                   f'<title>{_e(t["id"])} pass {t["pass"]}: {_e(state)}</title></polygon>')
        cx, cy = t["centre"]
        out.append(f'<text x="{cx:.1f}" y="{cy:.1f}" font-size="{size / 4:.1f}" text-anchor="middle" '
                   f'dominant-baseline="middle">{_e(t.get("number", t["seq"]))}</text>')
    for k in view["keepouts"]:
        out.append(f'<polygon points="{_pts(k["poly"])}" fill="#cf222e" fill-opacity="0.15" stroke="#cf222e" '
                   f'stroke-dasharray="{w / 150:.1f}" stroke-width="{w / 500:.2f}"><title>{_e(k["id"])} '
                   f'{_e(k["reason"])}</title></polygon>')
    for r in view["rejected"]:
        x, y = r["at"]
        d = size / 4
        out.append(f'<path d="M{x - d:.1f},{y - d:.1f}L{x + d:.1f},{y + d:.1f}M{x - d:.1f},{y + d:.1f}L{x + d:.1f},'
                   f'{y - d:.1f}" stroke="{STATE_COLOURS["rejected"]}" stroke-width="{size / 12:.2f}">'
                   f'<title>rejected {_e(r["id"])}: {_e(r["reason"])}</title></path>')
    out.append("</svg>")
    return "".join(out)


def _table(headers: list[str], rows: list[list[Any]], numeric: set[int] = frozenset()) -> str:
    if not rows:
        return "<p>none</p>"
    head = "".join(f"<th>{_e(h)}</th>" for h in headers)
    body = "".join("<tr>" + "".join(f'<td{" class=n" if i in numeric else ""}>{c}</td>' for i, c in enumerate(r)) + "</tr>"
                   for r in rows)
    return f"<table><tr>{head}</tr>{body}</table>"


def _kv(pairs: list[tuple[str, Any]]) -> str:
    return '<table class="kv">' + "".join(f"<tr><td>{_e(k)}</td><td>{v}</td></tr>" for k, v in pairs) + "</table>"


def render_html(record: dict[str, Any], plan: dict[str, Any] | None = None, picture_png: bytes | None = None) -> str:
    job, tot, chain = record["job"], record["totals"], record["chain"]
    parts = [f"<!doctype html><html lang=en><head><meta charset=utf-8><title>Quality record {_e(job['id'])}</title>"
             f"<style>{_CSS}</style></head><body>"]
    parts.append(f"<h1>Paint removal record: {_e(job.get('part_serial') or job['name'])}</h1>")
    parts.append(_kv([
        ("work order", _e(job.get("work_order")) or "<i>not given</i>"),
        ("part serial", _e(job.get("part_serial")) or "<i>not given</i>"),
        ("job", f"{_e(job['id'])} &ldquo;{_e(job['name'])}&rdquo;"),
        ("result", f'<span class="{"" if job["status"] == "complete" else "bad"}">{_e(job["status"])}</span>'),
        ("cell", _e(record["cell"]["id"])),
        ("loaded / started / ended", f"{_t(job.get('created'))} / {_t(job.get('started'))} / {_t(job.get('ended'))}"),
        ("operators", _e(", ".join(record["operators"]))),
        ("notes", _e(job.get("notes"))),
    ]))
    parts.append("<h2>Totals</h2>")
    states = ", ".join(f"{k} {v}" for k, v in sorted(tot["tile_states"].items()))
    parts.append(_kv([
        ("tiles", f"{tot['tiles']} ({_e(states)})"),
        ("laser-on time", f"{_e(tot['laser_on_s'])} s"),
        ("area stripped", f"{tot['area_stripped_m2'] * 1e4:.1f} cm² ({tot['area_stripped_m2']:.4f} m²)"
         if tot["area_stripped_m2"] is not None else ""),
        ("laser-on time per m²", f"{_e(tot['laser_s_per_m2'])} s/m²" if tot["laser_s_per_m2"] is not None else "n/a"),
        ("job time (start to end)", f"{_e(tot['job_s'])} s" if tot["job_s"] is not None else "n/a"),
        ("job time per m²", f"{_e(tot['job_s_per_m2'])} s/m²" if tot["job_s_per_m2"] is not None else "n/a"),
    ]))
    parts.append("<h2>Process</h2>")
    sw_rows = [[_t(s.get("ts")), _e(s.get("version")), f'<span class=mono>{_e(s.get("source_sha256"))}</span>',
                f'<span class=mono>{_e(s.get("config_hash"))}</span>', _e(s.get("config")), _e(s.get("calibration_id"))]
               for s in record["software"]]
    parts.append(_table(["started", "cellctl", "source SHA-256", "config SHA-256", "config", "calibration"], sw_rows))
    if record["recipes"]:
        keys = sorted({k for r in record["recipes"] for k in r if k != "ts"})
        parts.append("<h3>Recipe per layer</h3>")
        parts.append(_table(["time", *keys], [[_t(r["ts"]), *[_e(r.get(k)) for k in keys]] for r in record["recipes"]]))
    p = record["plan"]
    parts.append("<h2>Plan</h2>")
    parts.append(_kv([("tiles x passes", f"{p['tiles']} ({p['passes']} pass(es))"),
                      ("tile size", f"{p['tile_size_m'] * 1000:.1f} mm" if p.get("tile_size_m") else ""),
                      ("plan SHA-256", f'<span class=mono>{_e(p["sha256"])}</span>'),
                      ("metrics", _e(p.get("metrics"))),
                      ("rejected tiles", _e(", ".join(f"{r.get('id')}: {r.get('reason')}" for r in p["rejected"])))]))
    if plan and plan.get("tiles"):
        view = plan_view(plan)
        final = {t["seq"]: t["state"] for t in record["tiles"]}
        for ps in range(1, (view["passes"] or 1) + 1):
            parts.append(f"<h3>Pass {ps}, final tile states</h3>" + plan_svg(view, final, ps))
        parts.append('<p class=legend>' + "".join(f'<span><i style="background:{c}"></i>{s.replace("_", " ")}</span>'
                                                  for s, c in STATE_COLOURS.items() if s not in ("moving", "settled"))
                     + "</p>")
    if picture_png:
        parts.append("<h3>Plan picture as approved</h3>"
                     f'<img class=pic alt="plan picture" src="data:image/png;base64,{base64.b64encode(picture_png).decode()}">')
    parts.append("<h2>Passes</h2>")
    pkeys = sorted({k for ps in record["passes"] for k in ps} - {"pass", "tiles", "done", "skipped", "in_doubt",
                                                                   "area_m2", "laser_on_s", "recorded"})
    parts.append(_table(["pass", "tiles", "done", "skipped", "in doubt", "area done m²", "laser-on s", *pkeys],
                        [[ps["pass"], ps["tiles"], ps["done"], ps["skipped"], ps["in_doubt"], _e(ps["area_m2"]),
                          _e(ps["laser_on_s"]), *[_e(ps.get(k)) for k in pkeys]] for ps in record["passes"]],
                        {1, 2, 3, 4, 5, 6}))
    parts.append("<h2>Tiles</h2>")
    extra = sorted({k for t in record["tiles"] for k in t} - {
        "seq", "id", "pass", "state", "fired", "area_m2", "focus_error_m", "firing_at", "done_at", "laser_on_s",
        "interrupted_s", "faults", "decisions", "measurements"})
    rows = []
    for t in record["tiles"]:
        rows.append([t.get("number", t["seq"]), _e(t["id"]), t["pass"], _e(t["state"]), t["fired"],
                     _t(t["firing_at"][0]) if t["firing_at"] else "", _t(t["done_at"]), _e(t["laser_on_s"]),
                     f"{t['area_m2'] * 1e4:.2f}" if t.get("area_m2") is not None else "",
                     f"{t['focus_error_m'] * 1000:.2f}" if t.get("focus_error_m") is not None else "",
                     *[_e(t.get(k)) for k in extra],
                     _e("; ".join(f"{f['cause']} -> {f['reaction']}" for f in t["faults"])),
                     _e("; ".join(f"{d['operator']}: {d['decision']}" for d in t["decisions"]))])
    parts.append(_table(["#", "tile", "pass", "state", "fired", "first fired", "done", "laser-on s", "area cm²",
                         "focus err mm", *extra, "faults", "decisions"], rows, {0, 2, 4, 7, 8, 9}))
    parts.append("<h2>Faults</h2>")
    parts.append(_table(["time", "cause", "detail", "reaction", "state", "tile"],
                        [[_t(f["ts"]), _e(f["cause"]), _e(f["detail"]), _e(f["reaction"]),
                          f"{_e(f['state_before'])} &rarr; {_e(f['state_after'])}", _e(f["tile"])]
                         for f in record["faults"]]))
    parts.append("<h2>Operator commands</h2>")
    parts.append(_table(["time", "operator", "command", "arguments", "answer"],
                        [[_t(c["ts"]), _e(c["operator"]), _e(c["command"]),
                          _e({k: v for k, v in (c["args"] or {}).items() if v not in (None, [], {})}),
                          ("" if c["ok"] else '<span class=bad>refused: </span>') + _e(c["message"])]
                         for c in record["commands"]]))
    parts.append("<h2>Journal hash chain</h2>")
    parts.append(_kv([("this job's last entry", f"{_e(chain['job_last_entry'])} "
                                                f"<span class=mono>{_e(chain['job_last_hash'])}</span>"),
                      ("journal head when written", f"{_e(chain['head_entry'])} "
                                                    f"<span class=mono>{_e(chain['head_hash'])}</span>")]))
    parts.append("<p>`cellctl journal verify` on the cell's journal checks every entry up to this head.</p>")
    parts.append("</body></html>")
    return "".join(parts)
