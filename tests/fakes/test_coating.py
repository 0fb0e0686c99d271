"""The simulated paint: layer thickness per texel, ablation by recipe and layer, the colour the
camera sees, and the fake laser's tile ablating it."""

from __future__ import annotations

from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest

from cellctl.core import geometry
from cellctl.core.types import TilePattern
from cellctl.runtime.config import load_config
from fakes.coating import CoatingState, Variation, shot_from
from fakes.compose import open_fake, sim_context
from fakes.scenes import AERO_STACK, make_scene, scene_capture
from fakes.world import SimWorld

FLAT = Variation(thickness_variation=0.0, patches=0, edge_extra=0.0, weak_spots=0)


@pytest.fixture(scope="module")
def config():
    return load_config().config


def recipe(config, name):
    return config.recipes[name].laser_recipe(name)


def centre_shot(scene, coating, config, name, *, size=0.05, clip=None, fraction=1.0, passes=1, dz=0.0):
    """A tile centred on the part's middle, square to its normal, in focus (``dz`` off it)."""
    f = config.laser.focal_length
    c = scene.centre_base()
    n = scene.normal_base()
    T = geometry.frame_from_z_x(c + (f + dz) * n, -n, scene.T_base_part[:3, 0])
    return shot_from(T, size, clip, passes, recipe(config, name), config.laser_limits.nominal_power, f,
                     config.laser.depth_of_field, fraction)


def test_each_layers_recipe_takes_about_its_thickness_and_stops_at_the_next(config):
    scene = make_scene("layered_panel")
    cs = CoatingState(scene, AERO_STACK, FLAT)
    mid = cs.inside & (np.abs(cs.xy[..., 0]) < 0.01) & (np.abs(cs.xy[..., 1]) < 0.01)
    cs.apply(centre_shot(scene, cs, config, "topcoat_std"))
    top, primer, conv = (cs.thickness[k][mid] for k in range(3))
    assert np.all(top == 0)  # 80 um nominal: the recipe takes about 1.16 x that
    assert 15e-6 < primer.mean() < 25e-6  # the rest of the pulses dig a few um into the primer
    assert np.allclose(conv, 2e-6)  # below the conversion coat's threshold
    cs.apply(centre_shot(scene, cs, config, "topcoat_std"))  # a second topcoat pass (an overlap, say)
    assert np.allclose(cs.thickness[2][mid], 2e-6)  # still stops above the conversion coat
    cs.apply(centre_shot(scene, cs, config, "primer_std"))
    assert np.all(cs.thickness[1][mid] == 0) and np.allclose(cs.thickness[2][mid], 2e-6)
    assert cs.bare_rastered_m2 == 0
    r = cs.apply(centre_shot(scene, cs, config, "conversion_std"))
    assert np.all(cs.thickness[:, mid] == 0)
    assert r.bare_rastered_m2 == 0 and r.rastered_m2 == pytest.approx(0.05 * 0.05, rel=0.03)
    r = cs.apply(centre_shot(scene, cs, config, "conversion_std"))  # once more: all of it was bare
    assert r.bare_rastered_m2 == pytest.approx(r.rastered_m2) and r.bare_rastered_m2 > 0
    assert (cs.top_layer()[mid] == 3).all()


def test_a_recipe_below_a_layers_threshold_does_nothing_to_it(config):
    scene = make_scene("layered_panel")
    cs = CoatingState(scene, AERO_STACK, FLAT)
    cs.thickness[0] = 0.0  # topcoat gone: the primer is on top
    before = cs.thickness.copy()
    weak = replace(recipe(config, "conversion_std"), power=0.25)  # 0.42 mJ, 5.3 J/cm2: under the primer threshold
    f = config.laser.focal_length
    T = geometry.frame_from_z_x(scene.centre_base() + f * scene.normal_base(), -scene.normal_base(),
                                scene.T_base_part[:3, 0])
    cs.apply(shot_from(T, 0.05, None, 1, weak, 100.0, f, config.laser.depth_of_field))
    assert np.array_equal(cs.thickness, before)


def test_clip_fraction_and_focus_shape_what_is_rastered(config):
    scene = make_scene("layered_panel")
    cs = CoatingState(scene, AERO_STACK, FLAT)
    tri = ((-0.025, -0.025), (0.025, -0.025), (-0.025, 0.025))
    ii, jj, _ = cs.raster_mask(centre_shot(scene, cs, config, "topcoat_std", clip=tri))
    assert cs.area[ii, jj].sum() == pytest.approx(0.05 * 0.05 / 2, rel=0.05)
    ii, jj, _ = cs.raster_mask(centre_shot(scene, cs, config, "topcoat_std", fraction=0.25))
    assert cs.area[ii, jj].sum() == pytest.approx(0.05 * 0.05 / 4, rel=0.08)
    # 3 mm out of focus the spot is larger: fluence falls, less paint per pass
    a = CoatingState(scene, AERO_STACK, FLAT)
    a.apply(centre_shot(scene, a, config, "topcoat_std", dz=0.003))
    b = CoatingState(scene, AERO_STACK, FLAT)
    b.apply(centre_shot(scene, b, config, "topcoat_std"))
    assert a.thickness[0].sum() > b.thickness[0].sum() * 1.01 or a.thickness[1].sum() > b.thickness[1].sum()


def test_variation_is_seeded_and_leaves_patches_thicker(config):
    scene = make_scene("layered_panel")
    v = Variation.from_config(config.sim)
    a, b = CoatingState(scene, AERO_STACK, v), CoatingState(scene, AERO_STACK, v)
    assert np.array_equal(a.thickness, b.thickness) and np.array_equal(a.efficiency, b.efficiency)
    c = CoatingState(scene, AERO_STACK, replace(v, seed=v.seed + 1))
    assert not np.array_equal(a.thickness, c.thickness)
    t = a.thickness[0][a.inside]
    assert t.max() > 1.4 * 80e-6 and t.min() < 0.95 * 80e-6
    assert (a.efficiency[0][a.inside] < 0.8).any()


def test_the_camera_sees_the_top_layer_and_thin_films_blend(config):
    scene = make_scene("layered_panel")
    cs = CoatingState(scene, AERO_STACK, FLAT)
    x, y = np.array([0.0, 0.05, 0.1]), np.array([0.0, 0.0, 0.0])
    assert np.allclose(cs.srgb_at(x, y), AERO_STACK.layers[0].srgb, atol=0.6)
    i, j = cs.at(x, y)
    cs.thickness[0, i[1], j[1]] = 0.0  # primer shows
    cs.thickness[0, i[2], j[2]] = 0.5e-6  # half the topcoat's opaque thickness: a blend
    rgb = cs.srgb_at(x, y)
    assert np.allclose(rgb[1], AERO_STACK.layers[1].srgb, atol=0.6)
    assert np.all((rgb[2] - np.array(AERO_STACK.layers[1].srgb)) * (rgb[2] - np.array(AERO_STACK.layers[0].srgb)) <= 0.5)
    cap = scene_capture(scene, width=320, height=240, depth_noise=0.0, coating=cs)
    assert cap.color.shape == (240, 320, 3)


def test_the_fake_laser_ablates_the_tile_it_fires(config, tmp_path):
    config = load_config(None, ['sim.scene="layered_panel"', "sim.time_scale=0"]).config
    ctx = sim_context(config)
    world = SimWorld.of(ctx)
    laser, source = open_fake("laser", config, ctx), open_fake("laser_source", config, ctx)
    scene = world.scene
    f = config.laser.focal_length
    T = geometry.frame_from_z_x(scene.centre_base() + f * scene.normal_base(), -scene.normal_base(),
                                scene.T_base_part[:3, 0])
    world.register("robot", SimpleNamespace(truth=lambda: (tuple(geometry.matrix_to_pose(T)), False)))
    r = recipe(config, "topcoat_std")
    laser.write_recipe(r)
    source.write_recipe(r)
    source.emission_on()
    before = world.coating.thickness[0].sum()
    laser.load_pattern(TilePattern(size=0.05))
    laser.arm()
    laser.fire()
    assert laser.read_state().tile_done
    gone = before - world.coating.thickness[0].sum()
    assert gone * cs_area(world.coating) == pytest.approx(0.05 * 0.05 * 80e-6, rel=0.25)
    # with the source off the head rasters nothing onto the part
    source.emission_off()
    snapshot = world.coating.thickness.copy()
    laser.arm()
    laser.fire()
    assert laser.read_state().tile_done and np.array_equal(world.coating.thickness, snapshot)


def cs_area(cs) -> float:
    return float(cs.area[cs.inside].mean())
