import numpy as np
import pytest

from cellctl.core import geometry
from fakes.scenes import make_scene, scene_capture


@pytest.fixture(scope="module")
def capture_of():
    """Render a scene's first view (cached per module): ``capture_of(name, w, h, noise)``."""
    cache = {}

    def get(name: str, w: int = 640, h: int = 480, noise: float = 0.0005, view: int = 0, views: int = 1):
        key = (name, w, h, noise, view, views)
        if key not in cache:
            scene = make_scene(name)
            cache[key] = (scene, scene_capture(scene, width=w, height=h, view=view, views=views,
                                               depth_noise=noise, seed=view))
        return cache[key]

    return get


def truth_mask(scene, cap, tol=0.003):
    """Pixels whose depth lies on the true part (inside its outline, on its surface)."""
    from cellctl.perception.segment import camera_points

    P = camera_points(cap)
    valid = cap.depth > 0
    on = scene.on_part(geometry.transform_points(cap.T_base_camera, P[valid].astype(float)), tol)
    mask = np.zeros_like(valid)
    mask[valid] = on
    return mask


def true_errors(scene, surface, spacing=0.002):
    """The model against the true part: (distance of each true point from the model along the
    model's normal, angle between the true and the model normal in degrees, area weight, inside
    the model's domain), over true points sampled ``spacing`` apart."""
    import shapely

    _, p, w = scene.points_on_part(spacing)
    uvd = surface.project(p)
    inside = shapely.contains_xy(surface.domain, uvd[:, 0], uvd[:, 1])
    n = surface.normal(uvd[:, 0], uvd[:, 1])
    ang = np.degrees(np.arccos(np.clip(np.sum(scene.normal_at_base(p) * n, axis=1), -1.0, 1.0)))
    return uvd[:, 2], ang, w, inside
