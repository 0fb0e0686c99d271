"""Plan pictures an operator reads at a glance: the part as the laser sees it with its outline,
holes and tiles coloured by execution order; and a 3D view of operation points and beam axes."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from cellctl.planning.plan import Plan


def view_frame(plan: Plan) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(right, up, toward the laser) of the plan as the laser sees the part."""
    T = [t.T_base_tool() for t in plan.tiles if t.pass_ == 1]
    n = -np.mean([m[:3, 2] for m in T], axis=0)
    n /= np.linalg.norm(n)
    right = np.mean([m[:3, 0] for m in T], axis=0)
    right -= np.dot(right, n) * n
    right /= np.linalg.norm(right)
    up = np.cross(n, right)
    return right, up, n


def _corners(t, plan: Plan, ring=None) -> np.ndarray:
    T = t.T_base_tool()
    c = T[:3, 3] + plan.focal_length * T[:3, 2]
    if ring is None:
        h = t.size / 2
        ring = np.array([[-h, -h], [h, -h], [h, h], [-h, h]])
    return c + np.outer(ring[:, 0], T[:3, 0]) + np.outer(ring[:, 1], T[:3, 1])


def draw_plan(plan: Plan, path: str | Path, title: str = "") -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import PolyCollection
    from matplotlib.patches import Polygon as MplPolygon

    right, up, _ = view_frame(plan)
    origin = np.mean([t.waypoint for t in plan.tiles], axis=0) if plan.tiles else np.zeros(3)
    proj = lambda p: np.stack([(np.asarray(p) - origin) @ right, (np.asarray(p) - origin) @ up], axis=-1) * 1000.0  # noqa: E731
    tiles = [t for t in plan.tiles if t.pass_ == 1]
    fig, ax = plt.subplots(figsize=(11, 8.5), dpi=110)
    for ring in plan.outline:
        ax.add_patch(MplPolygon(proj(ring), closed=True, facecolor="#d9d9d9", edgecolor="black", lw=1.4, zorder=1))
    for ring in plan.holes:
        ax.add_patch(MplPolygon(proj(ring), closed=True, facecolor="white", edgecolor="black", lw=1.0, zorder=2))
    cmap = plt.get_cmap("viridis")
    n = max(len(tiles) - 1, 1)
    squares = [proj(_corners(t, plan)) for t in tiles]
    colors = [cmap(i / n) for i in range(len(tiles))]
    ax.add_collection(PolyCollection(squares, facecolors=[(*c[:3], 0.18) for c in colors],
                                     edgecolors=[(*c[:3], 0.9) for c in colors], linewidths=0.8, zorder=3))
    clipped = [(proj(_corners(t, plan, np.asarray(t.clip))), colors[i]) for i, t in enumerate(tiles) if t.clip]
    if clipped:
        ax.add_collection(PolyCollection([c for c, _ in clipped], facecolors=[(*k[:3], 0.55) for _, k in clipped],
                                         edgecolors="none", zorder=4))
    centres = np.array([proj(_corners(t, plan, np.zeros((1, 2))))[0] for t in tiles]) if tiles else np.zeros((0, 2))
    if len(centres) > 1:
        ax.plot(centres[:, 0], centres[:, 1], "-", color="#444444", lw=0.7, alpha=0.7, zorder=5)
    if len(centres):
        ax.plot(*centres[0], marker="o", color="green", ms=9, zorder=6, label="first tile")
        ax.plot(*centres[-1], marker="s", color="black", ms=7, zorder=6, label="last tile")
    if len(tiles) <= 200:
        for i, (t, c) in enumerate(zip(tiles, centres)):
            ax.text(c[0], c[1], str(i + 1), ha="center", va="center", fontsize=7 if t.size >= plan.tile_size else 5,
                    zorder=7, color="black")
    for r in plan.rejected:
        p = proj(np.asarray(r.waypoint))
        ax.plot(p[0], p[1], marker="x", color="red", ms=10, mew=2.5, zorder=8)
    if plan.rejected:
        ax.plot([], [], "x", color="red", mew=2.5, label=f"rejected ({len(plan.rejected)})")
    sm = plt.cm.ScalarMappable(cmap=cmap, norm=plt.Normalize(1, max(len(tiles), 1)))
    fig.colorbar(sm, ax=ax, fraction=0.035, pad=0.02, label="execution order")
    m = plan.metrics
    ax.set_title(title or "Ablation plan (as the laser sees the part, up is up)", fontsize=12)
    summary = (f"{len(tiles)} tiles x {plan.passes()} pass(es), tile {plan.tile_size * 1000:.0f} mm, "
               f"overlap {plan.overlap * 1000:.0f} mm | coverage {m.get('coverage', 0) * 100:.2f} % | "
               f"off part {m.get('off_part_fraction', 0) * 100:.2f} % | worst focus "
               f"{m.get('worst_focus_error_m', 0) * 1000:.2f} of {plan.depth_of_field * 500:.2f} mm | "
               f"split {m.get('split_tiles', 0)}")
    ax.text(0.5, -0.11, summary, transform=ax.transAxes, ha="center", fontsize=9)
    ax.set_xlabel("right of the part centre (mm)")
    ax.set_ylabel("up from the part centre (mm)")
    ax.set_aspect("equal")
    ax.autoscale_view()
    ax.grid(alpha=0.25)
    ax.legend(loc="upper right", fontsize=8)
    path = Path(path)
    fig.savefig(path, bbox_inches="tight")
    plt.close(fig)
    return path


def draw_plan_3d(plan: Plan, path: str | Path, cloud: np.ndarray | None = None) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tiles = [t for t in plan.tiles if t.pass_ == 1]
    fig = plt.figure(figsize=(10, 8), dpi=100)
    ax = fig.add_subplot(projection="3d")
    if cloud is not None and len(cloud):
        sel = cloud[:: max(1, len(cloud) // 6000)]
        ax.scatter(sel[:, 0], sel[:, 1], sel[:, 2], s=0.6, c="#555555", alpha=0.5, depthshade=False)
    T = np.array([t.T_base_tool() for t in tiles])
    ops = T[:, :3, 3]
    beams = T[:, :3, 2] * plan.focal_length
    colors = plt.get_cmap("viridis")(np.linspace(0, 1, max(len(tiles), 1)))
    ax.scatter(ops[:, 0], ops[:, 1], ops[:, 2], c=colors, s=12, depthshade=False)
    ax.quiver(ops[:, 0], ops[:, 1], ops[:, 2], beams[:, 0], beams[:, 1], beams[:, 2], colors=colors,
              arrow_length_ratio=0.05, linewidths=0.6)
    allp = np.vstack([ops, ops + beams] + ([cloud[:: max(1, len(cloud) // 2000)]] if cloud is not None and len(cloud) else []))
    mid, span = allp.mean(axis=0), (allp.max(axis=0) - allp.min(axis=0)).max() / 2
    ax.set_xlim(mid[0] - span, mid[0] + span)
    ax.set_ylim(mid[1] - span, mid[1] + span)
    ax.set_zlim(mid[2] - span, mid[2] + span)
    n = -beams.mean(axis=0)
    n /= np.linalg.norm(n)
    # look across the beams from the side, a little from the laser's side, so they show their length
    ax.view_init(elev=25.0, azim=float(np.degrees(np.arctan2(n[1], n[0]))) + 60.0)
    ax.set_xlabel("x base (m)")
    ax.set_ylabel("y base (m)")
    ax.set_zlabel("z base (m)")
    ax.set_title("Operation points and beam axes (base frame)")
    path = Path(path)
    fig.savefig(path, bbox_inches="tight")
    plt.close(fig)
    return path
