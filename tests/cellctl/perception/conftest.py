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
    import shapely

    from cellctl.perception.segment import camera_points

    P = camera_points(cap)
    valid = cap.depth > 0
    loc = scene.to_part(geometry.transform_points(cap.T_base_camera, P[valid].astype(float)))
    on = shapely.contains_xy(scene.outline, loc[:, 0], loc[:, 1]) & (
        np.abs(loc[:, 2] - scene.surface.height(loc[:, 0], loc[:, 1])) < tol)
    mask = np.zeros_like(valid)
    mask[valid] = on
    return mask
