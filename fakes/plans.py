"""Synthetic plans: a flat grid of tiles under a downward-pointing laser, for runs that should not
spend their time scanning and planning (invariant tests, benchmarks, fault runs on many tiles)."""

from __future__ import annotations

from pathlib import Path

from cellctl.planning.plan import Plan, Tile


def grid_plan(rows: int, cols: int, *, tile_size: float = 0.05, overlap: float = 0.005, focal_length: float = 0.254,
              depth_of_field: float = 0.004, origin: tuple[float, float, float] = (0.55, -0.2, 0.3),
              passes: int = 1) -> Plan:
    """``rows`` x ``cols`` tiles on the plane z = origin[2], serpentine order, every pass in turn; the
    laser tool frame points straight down (a rotation of pi about y, like the fake robot's home)."""
    pitch = tile_size - overlap
    tiles = []
    for p in range(1, passes + 1):
        for r in range(rows):
            cs = range(cols) if r % 2 == 0 else range(cols - 1, -1, -1)
            for c in cs:
                x, y, z = origin[0] + r * pitch, origin[1] + c * pitch, origin[2]
                tiles.append(Tile(
                    id=f"r{r:03d}c{c:03d}", row=r, col=c, pass_=p, size=tile_size,
                    waypoint=(x, y, z), normal=(0.0, 0.0, 1.0),
                    pose=(x, y, z + focal_length, 0.0, 3.141592653589793, 0.0),
                    area=tile_size * tile_size,
                ))
    return Plan(focal_length=focal_length, depth_of_field=depth_of_field, tile_size=tile_size, overlap=overlap,
                surface={"model": "plane", "synthetic": True}, tiles=tuple(tiles),
                metrics={"tiles": len(tiles), "synthetic": True}, meta={"source": "fakes.plans.grid_plan"})


def write_grid_plan(path: str | Path, rows: int, cols: int, **kw) -> Path:
    return grid_plan(rows, cols, **kw).save(path)


def nearest_tile(plan: Plan, pose, tolerance: float = 0.002) -> int | None:
    """Number (from 1, as the journal counts) of the first tile whose pose is within ``tolerance``
    metres of ``pose``."""
    best, best_d = None, tolerance
    for seq, t in enumerate(plan.tiles, start=1):
        d = sum((a - b) ** 2 for a, b in zip(t.pose[:3], pose[:3])) ** 0.5
        if d <= best_d:
            best, best_d = seq, d
    return best
