"""What the scan did not see, and the camera views that would see it (#18.2). Pure functions.

From the surface model, the measured cloud it was fitted to and the captures:

- **seen_report**: the part's area sampled over the model's (u, v) domain, each sample judged by
  the measured points around it: seen (some view within ``grazing_angle`` of its normal), seen
  only at grazing incidence, or not measured at all; and the outline walked just past its edge,
  asking whether any view would have seen the part there had it gone on (in the frame, facing the
  camera within ``grazing_angle``, not hidden behind the part). Where no view would have, the
  edge is *open*: the part may go on unseen (a limb of a wrapped part, a flank turned away, the
  image border).
- **propose_views**: camera poses (eye, target, T_base_camera) that see what is missing, each
  within the workspace box and passing the reach predicate, each keeping enough overlap with
  what is already seen to be registered, greedy by the missing area it sees.
- **require_seen**: the refusal, naming the missing area (m^2, where) and the open outline.

``plan_views`` is the one call the supervisor makes between scan and plan; see docs/perception.md.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import shapely
import structlog
from scipy import ndimage
from scipy.spatial import cKDTree
from shapely.geometry import Polygon

from cellctl.core import geometry
from cellctl.core.errors import PlanError
from cellctl.core.types import CameraIntrinsics, Capture

_log = structlog.get_logger(__name__)

CameraReach = Callable[[np.ndarray], "str | None"]  # T_base_camera -> None, or why the robot cannot hold it


@dataclass(frozen=True)
class ViewParams:
    grazing_angle: float = 70.0  # degrees between a surface's normal and the ray to the camera
    view_distance: float = 0.5  # metres from the surface a proposed view stands off
    max_views: int = 4  # further views one round may propose
    max_unseen_area: float = 5e-4  # m^2 of part seen only at grazing incidence or not at all a plan may go ahead with
    max_open_edge: float = 0.02  # metres of outline past which the part may go on unseen
    workspace_min: tuple[float, float, float] | None = None
    workspace_max: tuple[float, float, float] | None = None
    up: tuple[float, float, float] = (0.0, 0.0, 1.0)
    sample_spacing: float = 0.004  # metres between the samples that judge the part's area
    edge_probe: float = 0.006  # metres past the outline where an edge is probed
    edge_band: float = 0.02  # metres of unseen part counted past an open edge when ranking views
    min_overlap: float = 0.6  # share of a proposed view's predicted part that must already be seen (registration)
    frame_margin: int = 4  # pixels: a point this near the image border is not in the frame

    @classmethod
    def from_config(cls, config) -> "ViewParams":
        p = config.perception
        return cls(grazing_angle=p.grazing_angle, view_distance=p.view_distance, max_views=p.max_extra_views,
                   max_unseen_area=p.max_unseen_area, workspace_min=tuple(config.limits.workspace_min),
                   workspace_max=tuple(config.limits.workspace_max), up=tuple(config.frames.up))


@dataclass(frozen=True)
class Camera:
    """Where a view stands and what it sees: the pose and the pinhole model."""

    T_base_camera: np.ndarray
    intrinsics: CameraIntrinsics

    @property
    def eye(self) -> np.ndarray:
        return self.T_base_camera[:3, 3]

    def pixels(self, p_base: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(u, v, depth) of base-frame points in this camera's image."""
        p = geometry.transform_points(geometry.invert(self.T_base_camera), p_base)
        i = self.intrinsics
        z = p[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            return i.fx * p[:, 0] / z + i.ppx, i.fy * p[:, 1] / z + i.ppy, z

    def in_frame(self, p_base: np.ndarray, margin: int) -> np.ndarray:
        u, v, z = self.pixels(p_base)
        i = self.intrinsics
        return (z > 0.05) & (u >= margin) & (u <= i.width - 1 - margin) & (v >= margin) & (v <= i.height - 1 - margin)


@dataclass(frozen=True, eq=False)
class Region:
    kind: str  # "grazing" (seen only past the grazing angle), "unseen" (no measured point), "open edge"
    area: float  # m^2 (open edge: 0, the part beyond is unknown)
    length: float  # metres of outline (open edge), else 0
    centre: np.ndarray  # base frame
    normal: np.ndarray  # base frame, the surface's mean normal there
    best_incidence: float  # degrees: the best any view had there (nan: none saw it)
    worst_incidence: float = float("nan")  # degrees: the best any view had at the worst place of the region

    def describe(self) -> str:
        at = ", ".join(f"{c:.3f}" for c in self.centre)
        if self.kind == "open edge":
            return f"the part may go on unseen past {self.length:.2f} m of its outline near ({at}) m"
        how = ("not measured" if self.kind == "unseen" else
               f"seen only at {self.best_incidence:.0f}-{self.worst_incidence:.0f} deg incidence")
        return f"{self.area:.4f} m^2 {how} near ({at}) m"


@dataclass(frozen=True, eq=False)
class SeenReport:
    part_area: float  # m^2 of the model's domain
    seen_area: float  # m^2 seen within the grazing angle
    grazing_area: float
    unseen_area: float
    open_edge_length: float  # metres
    regions: tuple[Region, ...]  # largest first
    grazing_angle: float
    # the samples behind the figures, for proposing views
    p: np.ndarray = field(repr=False, default=None)
    n: np.ndarray = field(repr=False, default=None)
    w: np.ndarray = field(repr=False, default=None)
    bad: np.ndarray = field(repr=False, default=None)  # sample is grazing or unseen
    unseen: np.ndarray = field(repr=False, default=None)  # sample has no measured point near
    edge_p: np.ndarray = field(repr=False, default=None)  # probe points past open edges
    edge_n: np.ndarray = field(repr=False, default=None)
    edge_w: np.ndarray = field(repr=False, default=None)  # metres of outline each stands for

    @property
    def missing_area(self) -> float:
        return self.grazing_area + self.unseen_area

    def describe(self, limit: int = 3) -> str:
        parts = [r.describe() for r in self.regions[:limit]]
        more = len(self.regions) - limit
        return "; ".join(parts) + (f"; and {more} more" if more > 0 else "")


@dataclass(frozen=True, eq=False)
class ViewProposal:
    eye: np.ndarray  # base frame
    target: np.ndarray
    T_base_camera: np.ndarray
    sees_missing: float  # m^2 (open edges count edge_band deep) of what is missing it would see well
    overlap: float  # m^2 already seen that it sees too (what registers it)
    reason: str  # the region it is for


@dataclass(frozen=True, eq=False)
class ViewPlan:
    report: SeenReport
    proposals: tuple[ViewProposal, ...]


# --- what was seen -------------------------------------------------------------------------------


def _cameras(captures: Sequence[Capture]) -> list[Camera]:
    return [Camera(np.asarray(c.T_base_camera, dtype=float), c.intrinsics) for c in captures]


def _incidence(n: np.ndarray, p: np.ndarray, eye: np.ndarray) -> np.ndarray:
    to_eye = eye - p
    to_eye /= np.maximum(np.linalg.norm(to_eye, axis=-1, keepdims=True), 1e-12)
    return np.degrees(np.arccos(np.clip(np.sum(n * to_eye, axis=-1), -1.0, 1.0)))


class Occluder:
    """The part as the model has it (its domain grown by ``pad``, not the model's extrapolation
    beyond), tessellated for one question: does the ray from an eye reach a point unhindered?"""

    def __init__(self, surface, pad: float, step: float = 0.003):
        import open3d as o3d

        region = surface.domain.buffer(pad)
        minx, miny, maxx, maxy = region.bounds
        U, V = np.meshgrid(np.arange(minx, maxx + step, step), np.arange(miny, maxy + step, step), indexing="ij")
        nu, nv = U.shape
        verts = surface.point(U.ravel(), V.ravel()).reshape(-1, 3)
        i, j = np.meshgrid(np.arange(nu - 1), np.arange(nv - 1), indexing="ij")
        a = (i * nv + j).ravel()
        keep = shapely.contains_xy(region, (U[:-1, :-1] + step / 2).ravel(), (V[:-1, :-1] + step / 2).ravel())
        a = a[keep]
        tris = np.concatenate([np.stack([a, a + nv, a + nv + 1], 1), np.stack([a, a + nv + 1, a + 1], 1)])
        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(o3d.core.Tensor(verts.astype(np.float32)), o3d.core.Tensor(tris.astype(np.uint32)))

    def visible(self, eye: np.ndarray, p: np.ndarray, tol: float = 0.003) -> np.ndarray:
        import open3d as o3d

        d = p - eye
        L = np.linalg.norm(d, axis=1)
        rays = np.hstack([np.broadcast_to(eye, p.shape), d / L[:, None]]).astype(np.float32)
        t = self._scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
        return ~np.isfinite(t) | (t >= L - tol)


def _samples(surface, spacing: float):
    minx, miny, maxx, maxy = surface.domain.bounds
    gu, gv = np.meshgrid(np.arange(minx, maxx, spacing) + spacing / 2, np.arange(miny, maxy, spacing) + spacing / 2,
                         indexing="ij")
    inside = shapely.contains_xy(surface.domain, gu, gv)
    u, v = gu[inside], gv[inside]
    return inside, u, v


def seen_report(surface, captures: Sequence[Capture], params: ViewParams) -> SeenReport:
    """How well the scan saw the part: see the module's docstring."""
    if surface.cloud is None:
        raise PlanError("seen report: the surface model carries no measured cloud")
    cloud = surface.cloud
    spacing = max(params.sample_spacing, float(np.sqrt(surface.domain.area / 60_000)))
    grid, u, v = _samples(surface, spacing)
    p = surface.point(u, v)
    n = surface.normal(u, v)
    w = spacing * spacing * surface.area_element(u, v)
    # each sample by the measured points around it, each judged from the view that measured it
    reach = float(min(0.02, max(2.0 * spacing, 3.0 * np.percentile(cloud.footprint, 95))))
    dist, idx = cKDTree(cloud.points).query(p, k=12, distance_upper_bound=reach)
    near = np.isfinite(dist)
    j = np.where(near, idx, 0)
    # a point stands for its footprint; the outline runs a pixel or two past the last point
    near &= dist <= 1.5 * cloud.footprint[j] + spacing
    inc = _incidence(n[:, None, :], p[:, None, :], cloud.eyes[cloud.view[j]])
    best = np.where(near, inc, np.inf).min(axis=1)
    unseen = ~near.any(axis=1)
    grazing = ~unseen & (best > params.grazing_angle)
    bad = unseen | grazing

    regions = _area_regions(grid, p, n, w, best, unseen, grazing)
    occluder = Occluder(surface, 2 * params.edge_probe)
    edge_p, edge_n, edge_w, edge_regions = _open_edges(surface, _cameras(captures), params, occluder)
    regions = tuple(sorted(regions + edge_regions, key=lambda r: -(r.area + r.length * params.edge_band)))
    report = SeenReport(
        part_area=float(w.sum()), seen_area=float(w[~bad].sum()), grazing_area=float(w[grazing].sum()),
        unseen_area=float(w[unseen].sum()), open_edge_length=float(edge_w.sum()), regions=regions,
        grazing_angle=params.grazing_angle, p=p, n=n, w=w, bad=bad, unseen=unseen, edge_p=edge_p, edge_n=edge_n,
        edge_w=edge_w,
    )
    _log.info("seen report", part_m2=round(report.part_area, 5), grazing_m2=round(report.grazing_area, 5),
              unseen_m2=round(report.unseen_area, 5), open_edge_m=round(report.open_edge_length, 3))
    return report


def _area_regions(grid, p, n, w, best, unseen, grazing, min_area: float = 2e-5) -> list[Region]:
    out = []
    for kind, sel in (("unseen", unseen), ("grazing", grazing)):
        if not sel.any():
            continue
        img = np.zeros(grid.shape, dtype=bool)
        img[grid] = sel
        labels, count = ndimage.label(img, structure=np.ones((3, 3)))
        lab = labels[grid]
        for k in range(1, count + 1):
            m = lab == k
            area = float(w[m].sum())
            if area < min_area:
                continue
            c = (p[m] * w[m, None]).sum(axis=0) / area
            nn = (n[m] * w[m, None]).sum(axis=0)
            b = best[m][np.isfinite(best[m])]
            out.append(Region(kind, area, 0.0, p[m][np.argmin(np.linalg.norm(p[m] - c, axis=1))],
                              nn / np.linalg.norm(nn), float(b.min()) if b.size else float("nan"),
                              float(b.max()) if b.size else float("nan")))
    return out


def _rings(domain) -> list[np.ndarray]:
    polys = [domain] if isinstance(domain, Polygon) else list(getattr(domain, "geoms", []))
    return [np.asarray(r.coords) for pg in polys for r in [pg.exterior, *pg.interiors]]


def _open_edges(surface, cameras: list[Camera], params: ViewParams, occluder: Occluder):
    """Probe points just past the outline that no view would have seen well: (points, normals,
    metres of outline each, regions)."""
    step = 0.005
    mids, lengths, outward = [], [], []
    for ring in _rings(surface.domain):
        ring = np.asarray(shapely.segmentize(shapely.LineString(ring), step).coords)
        a, b = ring[:-1], ring[1:]
        seg = b - a
        L = np.linalg.norm(seg, axis=1)
        ok = L > 1e-9
        a, seg, L = a[ok], seg[ok], L[ok]
        perp = np.stack([seg[:, 1], -seg[:, 0]], axis=1) / L[:, None]
        mids.append(a + seg / 2)
        lengths.append(L)
        outward.append(perp)
    if not mids:
        z = np.zeros((0, 3))
        return z, z, np.zeros(0), []
    mid, length, perp = np.vstack(mids), np.concatenate(lengths), np.vstack(outward)
    eps = params.edge_probe
    # which way is out: the side the domain is not on
    plus_in = shapely.contains_xy(surface.domain, mid[:, 0] + 1e-4 * perp[:, 0], mid[:, 1] + 1e-4 * perp[:, 1])
    perp = np.where(plus_in[:, None], -perp, perp)
    q_uv = mid + eps * perp
    q = surface.point(q_uv[:, 0], q_uv[:, 1])
    nq = surface.normal(q_uv[:, 0], q_uv[:, 1])
    seen = np.zeros(len(q), dtype=bool)
    for cam in cameras:
        cand = ~seen & cam.in_frame(q, params.frame_margin) & (_incidence(nq, q, cam.eye) <= params.grazing_angle)
        if cand.any():
            idx = np.flatnonzero(cand)
            seen[idx[occluder.visible(cam.eye, q[idx])]] = True
    open_ = ~seen
    regions = []
    # runs of open probe points along the outline, one region each
    if open_.any():
        idx = np.flatnonzero(open_)
        breaks = np.flatnonzero((np.diff(idx) > 1) | (np.linalg.norm(np.diff(mid[idx], axis=0), axis=1) > 3 * step)) + 1
        for run in np.split(idx, breaks):
            Lr = float(length[run].sum())
            if Lr < 2 * step:
                continue
            c = q[run].mean(axis=0)
            nn = nq[run].sum(axis=0)
            best = min((float(np.min(_incidence(nq[run], q[run], cam.eye))) for cam in cameras), default=float("nan"))
            regions.append(Region("open edge", 0.0, Lr, q[run][np.argmin(np.linalg.norm(q[run] - c, axis=1))],
                                  nn / np.linalg.norm(nn), best))
    return q[open_], nq[open_], length[open_], regions


# --- views that would see it ----------------------------------------------------------------------


def look_at(eye: np.ndarray, target: np.ndarray, up: Sequence[float]) -> np.ndarray:
    """The camera pose the supervisor takes for (eye, target): look_at with the cell's up, any roll
    when looking straight along it."""
    up = np.asarray(up, dtype=float)
    T = geometry.look_at(eye, target, up)
    if abs(float(np.dot(T[:3, 2], up))) > 0.99:
        T = geometry.look_at(eye, target, [1.0, 0.0, 0.0])
    return T


def _tilted(n: np.ndarray, toward: np.ndarray, angles: Sequence[float], azimuths: int = 6, cone: float = 20.0):
    """View directions: ``n`` tilted toward ``toward`` by each of ``angles``, and a ring round ``n``."""
    n = n / np.linalg.norm(n)
    out = []
    t = toward - np.dot(toward, n) * n
    if np.linalg.norm(t) > 1e-6:
        t /= np.linalg.norm(t)
        for a in np.radians(angles):
            out.append(np.cos(a) * n + np.sin(a) * t)
    else:
        out.append(n)
    e1 = np.cross(n, [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    c = np.radians(cone)
    for k in range(azimuths):
        phi = 2 * np.pi * k / azimuths
        out.append(np.cos(c) * n + np.sin(c) * (np.cos(phi) * e1 + np.sin(phi) * e2))
    return out


def _sees(occluder: Occluder, cam: Camera, p: np.ndarray, n: np.ndarray, params: ViewParams,
          margin_deg: float = 5.0) -> np.ndarray:
    ok = cam.in_frame(p, params.frame_margin + 8) & (_incidence(n, p, cam.eye) <= params.grazing_angle - margin_deg)
    if ok.any():
        idx = np.flatnonzero(ok)
        ok[idx] = occluder.visible(cam.eye, p[idx])
    return ok


def propose_views(surface, report: SeenReport, captures: Sequence[Capture], params: ViewParams,
                  reach: CameraReach | None = None) -> list[ViewProposal]:
    """Greedy: the feasible view that sees the most of what is missing, until nothing is missing
    worth a view or ``max_views`` are proposed."""
    if not captures:
        raise PlanError("proposing views needs the captures already taken (their camera model and poses)")
    intr = captures[0].intrinsics
    eyes = np.array([np.asarray(c.T_base_camera)[:3, 3] for c in captures])
    tp = np.vstack([report.p[report.bad], report.edge_p])
    tn = np.vstack([report.n[report.bad], report.edge_n])
    tw = np.concatenate([report.w[report.bad], report.edge_w * params.edge_band])
    # what a new view must overlap to register: everything measured, grazing or not
    new = np.concatenate([report.unseen[report.bad], np.ones(len(report.edge_p), dtype=bool)])
    meas = ~report.unseen
    good_p, good_n, good_w = report.p[meas], report.n[meas], report.w[meas]
    remaining = np.ones(len(tp), dtype=bool)
    regions = list(report.regions[:6])
    occluder = Occluder(surface, 2 * params.edge_probe)
    proposals: list[ViewProposal] = []
    rejected: list[str] = []
    threshold = max(0.2 * params.max_unseen_area, 1e-5)
    while len(proposals) < params.max_views and tw[remaining].sum() > threshold and regions:
        best = None
        for region in regions:
            # the target: the remaining missing point nearest the region's centre
            cand = np.flatnonzero(remaining)
            if cand.size == 0:
                break
            k = cand[np.argmin(np.linalg.norm(tp[cand] - region.centre, axis=1))]
            target = tp[k]
            toward = eyes.mean(axis=0) - target
            toward /= np.linalg.norm(toward)
            for direction in _tilted(region.normal, toward, (0.0, 15.0, 30.0, 45.0)):
                eye = target + params.view_distance * direction
                if params.workspace_min is not None and params.workspace_max is not None and (
                        np.any(eye < params.workspace_min) or np.any(eye > params.workspace_max)):
                    rejected.append("outside the workspace box")
                    continue
                T = look_at(eye, target, params.up)
                cam = Camera(T, intr)
                s_missing = _sees(occluder, cam, tp, tn, params) & remaining
                gain = float(tw[s_missing].sum())
                if gain <= 0 or (best is not None and gain <= best[0]):
                    continue
                overlap = float(good_w[_sees(occluder, cam, good_p, good_n, params, margin_deg=-10.0)].sum())
                if overlap < params.min_overlap * (overlap + float(tw[s_missing & new].sum())):
                    rejected.append("too little overlap with what is seen to register")
                    continue
                why = reach(T) if reach is not None else None
                if why:
                    rejected.append(f"out of reach: {why}")
                    continue
                best = (gain, overlap, eye, target, T, s_missing, region)
        if best is None:
            break
        gain, overlap, eye, target, T, s_missing, region = best
        remaining &= ~s_missing
        proposals.append(ViewProposal(eye=eye, target=target, T_base_camera=T, sees_missing=gain, overlap=overlap,
                                      reason=region.describe()))
        regions = [r for r in regions if r is not region]
    if not proposals and report.missing_area + report.open_edge_length * params.edge_band > threshold and rejected:
        _log.warning("no view proposal is feasible", tried=len(rejected), first=rejected[0])
    return proposals


def require_seen(report: SeenReport, params: ViewParams, proposals: Sequence[ViewProposal] = ()) -> None:
    """Refuse a part that is not seen well enough, naming what is missing and where."""
    missing = report.missing_area
    open_edge = report.open_edge_length
    if missing <= params.max_unseen_area and open_edge <= params.max_open_edge:
        return
    what = []
    if missing > params.max_unseen_area:
        what.append(f"{missing:.4f} m^2 of {report.part_area:.4f} m^2 seen only past {report.grazing_angle:.0f} deg "
                    f"incidence or not at all (more than perception.max_unseen_area {params.max_unseen_area:.4f} m^2)")
    if open_edge > params.max_open_edge:
        what.append(f"{open_edge:.2f} m of its outline open (no view would have seen the part go on there)")
    hint = (f"take the {len(proposals)} proposed view(s)" if proposals else
            "no camera view within the workspace and reach sees it")
    raise PlanError(f"the part is not seen well enough: {' and '.join(what)}; where: {report.describe()} ({hint})")


def plan_views(surface, captures: Sequence[Capture], params: ViewParams, reach: CameraReach | None = None,
               final: bool = False) -> ViewPlan:
    """Between scan and plan: what is missing, and the views that would see it. Raises PlanError
    naming the missing area when the part is not seen well enough and no feasible view would help
    (or ``final``: no more views will be taken)."""
    report = seen_report(surface, captures, params)
    ok = report.missing_area <= params.max_unseen_area and report.open_edge_length <= params.max_open_edge
    if ok:
        return ViewPlan(report, ())
    proposals = () if final else tuple(propose_views(surface, report, captures, params, reach))
    if not proposals:
        require_seen(report, params)
    return ViewPlan(report, proposals)
