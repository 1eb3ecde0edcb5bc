"""Parameter resolution: defaults → preset → TOML → --set, with types checked and clear errors."""

from __future__ import annotations

import pytest

from sft3d.config import FileConfig, load_config_file, parse_set, resolve_params
from sft3d.errors import ConfigError


def test_defaults_and_nuscenes_preset():
    kitti = resolve_params("semantickitti", FileConfig(), {})["ground"]
    assert kitti.sensor_height == 1.723 and kitti.num_sectors_each_zone == (16, 32, 54, 32)
    nus = resolve_params("nuscenes", FileConfig(), {})["ground"]
    assert (nus.sensor_height, nus.th_seeds, nus.th_dist, nus.min_range) == (1.84, 0.5, 0.25, 2.0)
    assert nus.num_sectors_each_zone == (8, 16, 27, 16)


def test_toml_then_set_override_with_types(tmp_path):
    cfg = tmp_path / "run.toml"
    cfg.write_text('store = "elsewhere"\n[dataset]\nname = "semantickitti"\nsequences = ["00"]\n'
                   "[ground]\nsensor_height = 2\nstateful = false\nnum_sectors_each_zone = [4, 8, 8, 4]\n")
    fc = load_config_file(cfg)
    assert fc.store == "elsewhere" and fc.dataset["sequences"] == ["00"]
    p = resolve_params("semantickitti", fc, parse_set(["ground.sensor_height=1.9", "ground.num_iter=5"]))["ground"]
    assert p.sensor_height == 1.9 and isinstance(p.sensor_height, float)
    assert p.num_iter == 5 and p.stateful is False and p.num_sectors_each_zone == (4, 8, 8, 4)


@pytest.mark.parametrize("sets, message", [
    (["ground.nope=1"], "unknown parameter ground.nope"),
    (["ground.num_iter=2.5"], "expected an integer"),
    (["ground.stateful=maybe"], "expected true or false"),
    (["ground.sensor_height=high"], "expected a number"),
    (["clusters.x=1"], "unknown stage 'clusters'"),
    (["sensor_height=1"], "expected stage.param=value"),
])
def test_bad_overrides(sets, message):
    with pytest.raises(ConfigError, match=message):
        resolve_params("semantickitti", FileConfig(), parse_set(sets))


def test_bad_config_files(tmp_path):
    with pytest.raises(ConfigError, match="config file not found"):
        load_config_file(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[ground\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config_file(bad)
    bad.write_text("[groundd]\nx = 1\n")
    with pytest.raises(ConfigError, match=r"unknown section \[groundd\]"):
        load_config_file(bad)
    bad.write_text("[ground]\nsensor_height = 'tall'\n")
    with pytest.raises(ConfigError, match=f"{bad}: ground.sensor_height: expected a number"):
        resolve_params("semantickitti", load_config_file(bad), {})
