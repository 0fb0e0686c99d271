"""residue.png: what an inspection found, over the part as the laser sees it, with the rework tiles
an operator is asked to approve (or, after the last pass, what is reported left)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from cellctl.inspection.classify import REMAINS, SUBSTRATE, UNSEEN
from cellctl.inspection.residue import ResidueMap
from cellctl.planning.picture import view_frame
from cellctl.planning.plan import Plan


def _corners(t, plan: Plan, ring: np.ndarray | None = None) -> np.ndarray:
    """A tile's square (or clip ring, tile coordinates) on its focal plane, base frame."""
    T = t.T_base_tool()
    c = T[:3, 3] + plan.focal_length * T[:3, 2]
    if ring is None:
        h = t.size / 2
        ring = np.array([[-h, -h], [h, -h], [h, h], [-h, h]])
    return c + np.outer(ring[:, 0], T[:3, 0]) + np.outer(ring[:, 1], T[:3, 1])


def _frame(residue: ResidueMap, plan: Plan | None, follows: Plan | None):
    for p in (follows, plan):
        if p is not None and p.tiles:
            right, up, _ = view_frame(p)
            return right, up
    g = residue.classification.grid
    n = np.mean(g.n_base, axis=0)
    n /= np.linalg.norm(n)
    right = np.cross([0.0, 0.0, 1.0], n)
    if np.linalg.norm(right) < 1e-6:
        right = np.array([1.0, 0.0, 0.0])
    right /= np.linalg.norm(right)
    return right, np.cross(n, right)


def draw_residue(residue: ResidueMap, path: str | Path, plan: Plan | None = None, follows: Plan | None = None,
                 title: str = "") -> Path:
    """The texels coloured by what was judged there, and the rework tiles (clip polygons solid,
    their squares dotted)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import ListedColormap
    from matplotlib.patches import Patch

    c = residue.classification
    g = c.grid
    right, up = _frame(residue, plan, follows)
    origin = g.p_base.mean(axis=0)
    xy = np.stack([(g.p_base - origin) @ right, (g.p_base - origin) @ up], 1) * 1000.0
    step = g.step * 1000.0
    lo = xy.min(axis=0) - step
    ij = np.floor((xy - lo) / step).astype(int)
    shape = ij.max(axis=0) + 2
    # 0 background, 1 exposed, 2 substrate, 3 remains, 4 ignored speck, 5 unknown colour, 6 not seen
    code = np.full(len(xy), 1)
    code[c.category == SUBSTRATE] = 2
    code[c.category == REMAINS] = 3
    code[residue.ignored] = 4
    code[c.unknown] = 5
    code[c.category == UNSEEN] = 6
    img = np.zeros((shape[1], shape[0]), dtype=int)
    img[ij[:, 1], ij[:, 0]] = code
    layer = c.refs.names[c.layer]
    below = c.refs.names[c.layer + 1:-1]
    nxt = (below[0] + (" or below" if len(below) > 1 else "")) if below else "next layer"
    colours = ["#ffffff", "#9ecae1", "#d9d9d9", "#d62728", "#ff9896", "#ff7f0e", "#636363"]
    fig, ax = plt.subplots(figsize=(11, 8.5), dpi=110)
    ax.imshow(img, origin="lower", cmap=ListedColormap(colours), vmin=0, vmax=6, interpolation="nearest",
              extent=(lo[0], lo[0] + shape[0] * step, lo[1], lo[1] + shape[1] * step))
    if plan is not None:
        for t in plan.tiles:
            ring = np.asarray(t.clip) if t.clip else None
            pts = _corners(t, plan, ring)
            q = np.stack([(pts - origin) @ right, (pts - origin) @ up], 1) * 1000.0
            ax.fill(q[:, 0], q[:, 1], facecolor="none", edgecolor="#08306b", lw=0.9, zorder=3)
            sq = _corners(t, plan)
            s = np.stack([(sq - origin) @ right, (sq - origin) @ up], 1) * 1000.0
            ax.fill(s[:, 0], s[:, 1], facecolor="none", edgecolor="#08306b", lw=0.4, ls=":", zorder=3)
    legend = [Patch(color=colours[3], label=f"{layer} (or above) remains"), Patch(color=colours[1], label=f"{nxt} exposed"),
              Patch(color=colours[2], label="substrate"), Patch(color=colours[4], label="residue speck, ignored"),
              Patch(color=colours[5], label="unknown colour (counted as paint)"), Patch(color=colours[6], label="not seen")]
    if plan is not None:
        legend.append(Patch(facecolor="none", edgecolor="#08306b", label=f"rework tiles ({len(plan.tiles)})"))
    ax.legend(handles=legend, loc="upper right", fontsize=8)
    s = residue.summary()
    what = (f"rework: {len(plan.tiles)} tiles, {plan.metrics.get('ablated_area_m2', 0) * 1e4:.1f} cm2 rastered"
            if plan is not None else ("nothing left" if residue.residue_area <= 0 else "reported: no more passes"))
    ax.set_title(title or f"Residue after the pass over {layer}", fontsize=12)
    ax.text(0.5, -0.1, f"residue {s['residue_area_m2'] * 1e4:.2f} cm2 ({s['residue_fraction'] * 100:.2f} % of "
            f"{s['part_area_m2'] * 1e4:.0f} cm2) in {s['residue_regions']} region(s) | region with margin "
            f"{s['rework_area_m2'] * 1e4:.2f} cm2 | {what} | shading: {s['shading_from']}",
            transform=ax.transAxes, ha="center", fontsize=8.5)
    ax.set_xlabel("right of the part centre (mm)")
    ax.set_ylabel("up from the part centre (mm)")
    ax.set_aspect("equal")
    ax.grid(alpha=0.2)
    path = Path(path)
    fig.savefig(path, bbox_inches="tight")
    plt.close(fig)
    return path
