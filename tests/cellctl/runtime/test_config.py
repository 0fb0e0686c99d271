import pytest

from cellctl.core.errors import ConfigError
from cellctl.runtime.config import apply_overrides, load_config, parse_override


def write(tmp_path, text: str):
    p = tmp_path / "cell.toml"
    p.write_text(text)
    return p


def sim_text(sim_config_path) -> str:
    return sim_config_path.read_text()


def test_sim_config_is_valid(sim_config_path):
    c = load_config(sim_config_path).config
    assert c.devices.robot == "fake://"
    assert c.laser.tile_size == 0.05
    assert c.T_flange_laser.shape == (4, 4)


def test_default_is_the_sim_config():
    assert load_config().config.cell.id == "sim-1"


def test_negative_tile_size_names_key_and_value(sim_config_path):
    with pytest.raises(ConfigError) as err:
        load_config(sim_config_path, ["laser.tile_size=-0.05"])
    assert str(err.value) == f"{sim_config_path}: laser.tile_size: must be > 0, got -0.05"


def test_wrong_type(tmp_path, sim_config_path):
    p = write(tmp_path, sim_text(sim_config_path).replace("focal_length = 0.254", 'focal_length = "long"'))
    with pytest.raises(ConfigError, match=r"cell.toml: laser.focal_length: must be a number, got 'long'"):
        load_config(p)


def test_missing_key(tmp_path, sim_config_path):
    p = write(tmp_path, sim_text(sim_config_path).replace("depth_of_field = 0.004\n", ""))
    with pytest.raises(ConfigError, match=r"laser.depth_of_field: required key is missing"):
        load_config(p)


def test_unknown_key(tmp_path, sim_config_path):
    p = write(tmp_path, sim_text(sim_config_path).replace("[laser]\n", "[laser]\nfocus = 3\n"))
    with pytest.raises(ConfigError, match=r"laser.focus: unknown key"):
        load_config(p)


def test_unknown_section(tmp_path, sim_config_path):
    p = write(tmp_path, sim_text(sim_config_path) + "\n[lazer]\npower = 1\n")
    with pytest.raises(ConfigError, match=r"lazer: unknown key"):
        load_config(p)


def test_broken_toml_names_file(tmp_path):
    p = write(tmp_path, "[cell\nid = 1")
    with pytest.raises(ConfigError, match=r"cell.toml: not valid TOML"):
        load_config(p)


def test_missing_file(tmp_path):
    with pytest.raises(ConfigError, match="no such config file"):
        load_config(tmp_path / "nope.toml")


def test_non_rigid_transform(sim_config_path):
    with pytest.raises(ConfigError, match="frames.T_flange_laser: must be a rigid transform"):
        load_config(sim_config_path, ["frames.T_flange_laser=[[2,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]"])


def test_ur_pose_transform_accepted(sim_config_path):
    c = load_config(sim_config_path, ["frames.T_flange_laser=[0, 0, 0.12, 0, 0, 1.5707963]"]).config
    assert abs(c.T_flange_laser[2, 3] - 0.12) < 1e-12
    assert abs(c.T_flange_laser[0, 1] + 1.0) < 1e-6


def test_overlap_must_be_smaller_than_tile(sim_config_path):
    with pytest.raises(ConfigError, match="plan.overlap .* must be smaller than laser.tile_size"):
        load_config(sim_config_path, ["plan.overlap=0.06"])


UR = 'devices.robot="ur-rtde://10.0.0.2"'


def test_robot_laser_output_and_export_fire_output_must_agree(sim_config_path):
    with pytest.raises(ConfigError, match=r"export.fire_output \(0\) and driver.robot.laser_output \(5\)"):
        load_config(sim_config_path, [UR, "driver.robot.laser_output=5"])
    loaded = load_config(sim_config_path, [UR, "driver.robot.laser_output=5", "export.fire_output=5"])
    assert loaded.config.export.fire_output == 5
    with pytest.raises(ConfigError, match=r"driver.robot.laser_output: "):
        load_config(sim_config_path, [UR, "driver.robot.laser_output='x'"])


def test_bad_driver_url(sim_config_path):
    with pytest.raises(ConfigError, match="devices.robot: must be a driver URL"):
        load_config(sim_config_path, ["devices.robot='robot'"])
    with pytest.raises(ConfigError, match=r"no robot driver for kuka://"):
        load_config(sim_config_path, ["devices.robot='kuka://1.2.3.4'"])


def test_driver_options_are_validated(sim_config_path):
    with pytest.raises(ConfigError, match=r"driver.robot.reach: must be > 0, got -1"):
        load_config(sim_config_path, ["driver.robot.reach=-1"])


def test_overrides_parse_toml_values():
    assert parse_override("laser.tile_size=0.04") == (["laser", "tile_size"], 0.04)
    assert parse_override("cell.name=Bay 3") == (["cell", "name"], "Bay 3")
    assert parse_override("plan.clip=false") == (["plan", "clip"], False)
    with pytest.raises(ConfigError, match="expected KEY=VALUE"):
        parse_override("laser.tile_size")
    assert apply_overrides({"a": {"b": 1}}, ["a.c=2"]) == {"a": {"b": 1, "c": 2}}


def test_reactions_merge_defaults(sim_config_path):
    c = load_config(sim_config_path, ["interlocks.reactions={door_closed='abort'}"]).config
    assert c.interlocks.reactions["door_closed"] == "abort"
    assert c.interlocks.reactions["estop_ok"] == "abort"
    with pytest.raises(ConfigError, match="unknown trip 'door'"):
        load_config(sim_config_path, ["interlocks.reactions={door='abort'}"])


def test_example_config_is_valid(repo_root):
    """Every key of it is commented: tests/drivers/test_config_fragments.py checks the whole file."""
    config = load_config(repo_root / "config" / "cell.example.toml").config
    assert config.devices.robot.startswith("ur-rtde://")
