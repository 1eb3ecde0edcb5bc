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
    cfg.write_text(
        'store = "elsewhere"\n[dataset]\nname = "semantickitti"\nsequences = ["00"]\n'
        "[ground]\nsensor_height = 2\nstateful = false\nnum_sectors_each_zone = [4, 8, 8, 4]\n"
    )
    fc = load_config_file(cfg)
    assert fc.store == "elsewhere" and fc.dataset["sequences"] == ["00"]
    p = resolve_params("semantickitti", fc, parse_set(["ground.sensor_height=1.9", "ground.num_iter=5"]))["ground"]
    assert p.sensor_height == 1.9 and isinstance(p.sensor_height, float)
    assert p.num_iter == 5 and p.stateful is False and p.num_sectors_each_zone == (4, 8, 8, 4)


@pytest.mark.parametrize(
    "sets, message",
    [
        (["ground.nope=1"], "unknown parameter ground.nope"),
        (["ground.num_iter=2.5"], "expected an integer"),
        (["ground.stateful=maybe"], "expected true or false"),
        (["ground.sensor_height=high"], "expected a number"),
        (["clusters.x=1"], "unknown stage 'clusters'"),
        (["sensor_height=1"], "expected stage.param=value"),
    ],
)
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
    with pytest.raises(ConfigError, match=f"{bad}: ground.sensor_height=tall: expected a number"):
        resolve_params("semantickitti", load_config_file(bad), {})


@pytest.mark.parametrize(
    "sets, message",
    [
        (
            ["cluster.method=kmeans"],
            "--set: cluster.method=kmeans: expected one of 'sft3d', 'hdbscan', 'hdbscan-approx' or 'fast_hdbscan'",
        ),
        (["aggregate.window=0"], r"--set: aggregate.window=0: must be ≥ 1"),
        (["link.iou_threshold=1.5"], r"--set: link.iou_threshold=1.5: must be ≤ 1"),
        (["synth.scale_min=1.2", "synth.scale_max=1.1"], r"synth.scale_min \(1.2\) must be ≤ synth.scale_max \(1.1\)"),
    ],
)
def test_a_bad_value_is_one_line_naming_key_value_and_what_is_allowed(sets, message):
    with pytest.raises(ConfigError, match=message) as e:
        resolve_params("semantickitti", FileConfig(), parse_set(sets))
    assert "\n" not in str(e.value)


def test_parameters_are_frozen_and_reject_unknown_keys():
    from pydantic import ValidationError

    p = resolve_params("semantickitti", FileConfig(), {})["ground"]
    with pytest.raises(ValidationError):
        p.sensor_height = 2.0
    with pytest.raises(ValidationError):
        type(p)(nope=1)


def test_config_command_prints_toml_that_config_reads_back(small_tree, tmp_path):
    from click.testing import CliRunner

    from sft3d.app.configuration import resolved_config
    from sft3d.app.project import Options
    from sft3d.cli import main

    args = [
        "--root",
        str(small_tree),
        "--store",
        str(tmp_path / "s"),
        "--sequences",
        "00,01",
        "--set",
        "ground.num_sectors_each_zone=8,16,27,16",
        "--set",
        "cluster.method=hdbscan",
        "--set",
        "aggregate.grid=false",
        "--set",
        "link.iou_threshold=0.4",
    ]
    r = CliRunner().invoke(main, ["config", *args])
    assert r.exit_code == 0, r.output
    toml = tmp_path / "run.toml"
    toml.write_text(r.output)
    again = resolved_config(Options(config=str(toml)))
    first = resolved_config(
        Options(
            root=str(small_tree),
            store=str(tmp_path / "s"),
            sequences="00,01",
            sets=tuple(a for a in args[6:] if a != "--set"),
        )
    )
    assert again == first
    assert again["ground"]["num_sectors_each_zone"] == [8, 16, 27, 16]
    assert again["cluster"]["method"] == "hdbscan" and again["aggregate"]["grid"] is False
    assert again["dataset"]["sequences"] == ["00", "01"]


def test_a_bad_value_stops_before_any_unit_runs(small_tree, tmp_path):
    from click.testing import CliRunner

    from sft3d.cli import main

    store = tmp_path / "s"
    r = CliRunner().invoke(
        main, ["run", "link", "--root", str(small_tree), "--store", str(store), "--set", "cluster.min_samples=0"]
    )
    assert r.exit_code == 2
    assert r.output.strip().splitlines() == ["error: --set: cluster.min_samples=0: must be ≥ 1"]
    assert not store.exists()  # nothing ran, not even ground
