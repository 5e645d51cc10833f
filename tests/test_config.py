"""Config loading: the defaults file equals Config(), and every kind of bad input is named."""

import dataclasses
from pathlib import Path

import pytest

from hvs_jax import config as C

ROOT = Path(__file__).resolve().parents[1]


def test_default_toml_equals_dataclass_defaults():
    assert C.load(ROOT / "configs" / "default.toml") == C.Config()


def test_every_config_in_configs_dir_loads():
    paths = sorted((ROOT / "configs").glob("*.toml"))
    assert paths, "configs/ holds no TOML file"
    for p in paths:
        assert isinstance(C.load(p), C.Config), p


def test_every_term_has_unit_and_source():
    def walk(cls):
        for f in dataclasses.fields(cls):
            default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
            if dataclasses.is_dataclass(default):
                yield from walk(type(default))
            else:
                yield f

    terms = list(walk(C.Config))
    assert len(terms) >= 15
    for f in terms:
        assert f.metadata.get("unit") and f.metadata.get("source"), f.name


def _write(tmp_path, text):
    p = tmp_path / "c.toml"
    p.write_text(text)
    return p


@pytest.mark.parametrize(
    "text, fragment",
    [
        ("[workcell]\nmount_heigth_m = 1.5\n", "unknown config key 'workcell.mount_heigth_m'"),
        ("[wokcell]\n", "unknown config key 'wokcell'"),
        ("[workcell]\nmount_height_m = 'high'\n", "'workcell.mount_height_m' must be a number"),
        ("[workcell]\nmount_height_m = true\n", "'workcell.mount_height_m' must be a number"),
        ("[workcell]\nmount_height_m = 9.0\n", "'workcell.mount_height_m' = 9.0 is out of range"),
        ("[sim]\ntimestep_s = -0.001\n", "'sim.timestep_s' = -0.001 is out of range"),
        ("[arm]\nkp_nm_per_rad = [1.0, 2.0]\n", "'arm.kp_nm_per_rad' must have 6 entries"),
        ("[workcell]\nkinect_positions_m = [[1, 1, 1]]\n", "'workcell.kinect_positions_m' must have 4 entries"),
        ("[workcell]\ntool = 'hammer'\n", "'workcell.tool' = 'hammer' is not one of"),
        ("[sim]\nintegrator = 3\n", "'sim.integrator' must be a string"),
        ("workcell = 3\n", "'workcell' must be a table"),
        ("[workspace]\nbox_min_m = [0.0, 0.0, 2.0]\n", "workspace.box_min_m[2] must be below"),
        ("[sim]\ncontrol_dt_s = 0.001\ntimestep_s = 0.002\n", "sim.control_dt_s must be at least"),
        ("[workcell\n", "is not valid TOML"),
    ],
)
def test_bad_config_is_named(tmp_path, text, fragment):
    with pytest.raises(C.ConfigError) as e:
        C.load(_write(tmp_path, text))
    assert fragment in str(e.value)


def test_missing_file():
    with pytest.raises(C.ConfigError, match="config file not found"):
        C.load("/nonexistent/hvs.toml")


def test_partial_file_keeps_other_defaults(tmp_path):
    cfg = C.load(_write(tmp_path, "[workcell]\nmount_height_m = 1.5\n"))
    assert cfg.workcell.mount_height_m == 1.5
    assert cfg.arm == C.ArmConfig() and cfg.sim == C.SimConfig()


def test_replace_overrides_and_checks():
    cfg = C.replace(C.Config(), {"workcell.mount_height_m": 1.7, "sim.timestep_s": 0.001})
    assert (cfg.workcell.mount_height_m, cfg.sim.timestep_s) == (1.7, 0.001)
    with pytest.raises(C.ConfigError, match="unknown config key 'sim.dt'"):
        C.replace(C.Config(), {"sim.dt": 0.1})
    with pytest.raises(C.ConfigError, match="out of range"):
        C.replace(C.Config(), {"sim.timestep_s": 1.0})


def test_to_dict_round_trips():
    assert C.from_dict(C.to_dict(C.Config())) == C.Config()
