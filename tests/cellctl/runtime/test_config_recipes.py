"""Recipes, coating stacks and inspection keys: refused at load with one line naming the recipe
(or stack) and the field; a recipes file merged in."""

from __future__ import annotations

import shutil

import pytest

from cellctl.core.errors import ConfigError
from cellctl.core.types import LaserRecipe
from cellctl.runtime.config import load_config


def refused(overrides, path=None) -> str:
    with pytest.raises(ConfigError) as e:
        load_config(path, overrides)
    msg = str(e.value)
    assert "\n" not in msg
    return msg


def test_the_sim_configs_recipes_and_stacks():
    c = load_config().config
    recipes = c.stack_recipes("aero_3layer")
    assert [r.name for r in recipes] == ["topcoat_std", "primer_std", "conversion_std"]
    assert isinstance(recipes[0], LaserRecipe) and recipes[0].id == "topcoat_std@1"
    assert recipes[0].dose(c.laser_limits.nominal_power) == pytest.approx(90 / (2.0 * 60e-6))
    assert c.stacks["aero_keep_conversion"].substrate_color == (198, 166, 92)


@pytest.mark.parametrize("override, words", [
    ("recipes.topcoat_std.scan_speed=12", "recipes.topcoat_std (version 1): scan_speed 12 m/s is above "
                                          "laser_limits.scan_speed_max 10 m/s"),
    ("recipes.primer_std.line_pitch=1e-6", "recipes.primer_std (version 1): line_pitch 1e-06 m is below laser_limits.line_pitch_min"),
    ("recipes.topcoat_std.prf=50e3", "recipes.topcoat_std (version 1): prf 50000 Hz at power 0.9 makes 1.8 mJ pulses"),
    ("recipes.topcoat_std.pulse_duration=1e-6", "recipes.topcoat_std (version 1): pulse_duration 1e-06 s is above"),
    ("recipes.topcoat_std.passes=40", "recipes.topcoat_std (version 1): passes 40 is above laser_limits.passes_max 20"),
    ("recipes.topcoat_std.power=1.5", "recipes.topcoat_std.power: must be <= 1, got 1.5"),
    ("recipes.topcoat_std.speed=2", "recipes.topcoat_std.speed: unknown key"),
    ("laser_limits.scan_speed_max=1.5", "recipes.topcoat_std (version 1): scan_speed 2 m/s is above laser_limits.scan_speed_max 1.5"),
])
def test_a_recipe_past_a_limit_is_refused_naming_the_recipe_and_field(override, words):
    assert words in refused([override])


def test_stacks_name_known_recipes_and_colours_inspection_can_tell_apart():
    assert "stacks.aero_3layer.layers[1] (primer): no recipe named 'primer_fast'" in refused(
        ['stacks.aero_3layer.layers=[{name="topcoat", recipe="topcoat_std", color=[222,224,226]},'
         '{name="primer", recipe="primer_fast", color=[186,196,92]}]'])
    msg = refused(['inspect.substrate_color=[220, 223, 227]'])
    assert "stacks.aero_3layer: topcoat [222, 224, 226] and substrate [220, 223, 227] are only delta E" in msg
    assert "2 x inspect.color_margin = 12" in msg
    assert "must be an sRGB colour" in refused(['inspect.substrate_color=[300, 0, 0]'])
    assert "process.stack: no stack named 'nope'; known: aero_3layer, aero_keep_conversion" in refused(
        ['process.stack="nope"'])
    assert "layer 'topcoat' appears twice" in refused(
        ['stacks.x.layers=[{name="topcoat", recipe="topcoat_std", color=[1,2,3]},'
         '{name="topcoat", recipe="topcoat_std", color=[200,2,3]}]'])


def test_a_recipes_file_is_merged_and_its_errors_name_it(tmp_path, sim_config_path):
    cfg = tmp_path / "cell.toml"
    shutil.copy(sim_config_path, cfg)
    (tmp_path / "recipes").mkdir()
    shop = tmp_path / "recipes" / "shop.toml"
    shop.write_text('[recipes.fast_top]\nversion = 2\npower = 1.0\nprf = 200e3\npulse_duration = 50e-9\n'
                    'scan_speed = 4.0\nline_pitch = 50e-6\n\n[stacks.shop]\nlayers = [{ name = "paint", recipe = '
                    '"fast_top", color = [30, 60, 140] }]\n')
    c = load_config(cfg, ['process.recipes_file="recipes/shop.toml"', 'process.stack="shop"']).config
    assert c.recipes["fast_top"].version == 2 and c.stack_recipes("shop")[0].id == "fast_top@2"
    shop.write_text(shop.read_text().replace("scan_speed = 4.0", "scan_speed = 40.0"))
    msg = refused(['process.recipes_file="recipes/shop.toml"'], cfg)
    assert msg.startswith(f"{cfg} (with {shop}): recipes.fast_top (version 2): scan_speed 40 m/s")
    shop.write_text("[recipes.topcoat_std]\nversion = 9\n")
    assert "recipes.topcoat_std is defined here and in" in refused(['process.recipes_file="recipes/shop.toml"'], cfg)
    shop.write_text("[laser]\npower = 1\n")
    assert "a recipes file holds only [recipes.*] and [stacks.*]" in refused(['process.recipes_file="recipes/shop.toml"'], cfg)
    assert "no such config file" in refused(['process.recipes_file="recipes/none.toml"'], cfg)
