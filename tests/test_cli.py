"""The command line through click's CliRunner: every command, JSON output, errors, and help examples."""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner

from sft3d.cli import main
from sft3d.io.export import read_seg
from sft3d.io.ragged import RaggedGroup


@pytest.fixture
def cli(small_tree, tmp_path):
    runner = CliRunner()
    store = tmp_path / "store"

    def invoke(*args, expect=0):
        r = runner.invoke(main, [*args, "--root", str(small_tree), "--store", str(store)])
        assert r.exit_code == expect, (r.output, r.exception)
        return r

    invoke.store = store
    invoke.runner = runner
    return invoke


# commands that write a dataset rather than work on one: the pipeline options mean nothing to them
WRITES_DATASETS = {"simulate"}


def _commands():
    return sorted(main.commands)


def test_every_command_has_help_with_an_example():
    runner = CliRunner()
    top = runner.invoke(main, ["--help"])
    assert top.exit_code == 0 and "Example:" in top.output
    for name in _commands():
        r = runner.invoke(main, [name, "--help"])
        assert r.exit_code == 0, name
        assert "Example:" in r.output, f"`sft3d {name} --help` has no example"
        example = r.output.split("Example:")[1].strip().splitlines()[0].strip()
        assert example.startswith(f"sft3d {name}"), example
        if name in WRITES_DATASETS:
            continue
        for opt in ("--store", "--dataset", "--root", "--sequences", "--config", "--set"):
            assert opt in r.output, f"{name} lacks {opt}"


def test_run_status_inspect_export(cli, tmp_path):
    r = cli("status", "--json")
    assert [(s["stage"], s["label"]) for s in json.loads(r.output)] == [
        (name, "MISSING")
        for name in (
            "ground",
            "aggregate",
            "cluster",
            "link",
            "validmap",
            "objects",
            "synth",
            "pretrain",
            "train",
            "infer",
        )
    ]
    cli("run", "ground", "-q")
    st = {s["stage"]: s for s in json.loads(cli("status", "--json").output)}
    assert st["ground"]["state"] == "FRESH" and st["ground"]["done"] == st["ground"]["total"] == 3
    assert st["aggregate"]["state"] == "MISSING"

    info = json.loads(cli("inspect", "ground", "--json").output)
    assert info["complete"] and info["stage"] == "ground"
    assert {(a["unit"], a["array"]) for a in info["arrays"]} == {
        (s, n) for s in ("00", "01", "02") for n in ("ground", "offsets")
    }
    ground_rows = [a for a in info["arrays"] if a["array"] == "ground"]
    assert all(a["dtype"] == "bool" for a in ground_rows)
    tables = {t["unit"]: t for t in info["tables"]}
    assert tables["01"]["rows"] == 4 and tables["01"]["schema"]["n_ground"] == "int64"
    per_scan = info["extra"]["per_scan"]
    assert len(per_scan["scan"]) == 12 and all(0.3 < g < 0.95 for g in per_scan["ground_share"])
    # what inspect reports agrees with the artifact itself
    g = RaggedGroup(tmp_path / "store" / "ground" / info["fingerprint"][:12] / "00" / "ground.zarr")
    assert info["units"]["00"]["stats"]["n_ground"] == int(g["ground"].sum())
    assert "ground_vs_labels" in info["manifest"]["summary"]

    human = cli("inspect", "ground").output
    assert "per scan" in human and "ground.zarr" in human

    out = tmp_path / "exp"
    cli("export", "ground", "--out", str(out))
    files = sorted(p.relative_to(out).as_posix() for p in out.rglob("*.seg"))
    assert files == [f"{s:02d}/{i:06d}.seg" for s in range(3) for i in range(4)]
    g01 = RaggedGroup(g.path.parent.parent / "01" / "ground.zarr")
    seg = read_seg(out / "01" / "000002.seg")
    assert seg.dtype == np.int32
    np.testing.assert_array_equal(seg, g01.scan("ground", 2))
    cli("export", "ground", "--out", str(tmp_path / "lab"), "--format", "label")
    lab = np.fromfile(tmp_path / "lab" / "00" / "000000.label", dtype=np.uint32)
    np.testing.assert_array_equal(lab >> 16, g.scan("ground", 0).astype(np.uint32))
    assert not (lab & 0xFFFF).any()


def test_stale_cause_and_gc(cli):
    cli("run", "ground", "-q")
    r = cli("status", "--set", "ground.sensor_height=1.9")
    assert "STALE" in r.output and "sensor_height: 1.723 → 1.9" in r.output
    cli("run", "ground", "-q", "--set", "ground.sensor_height=1.9")
    r = cli("gc", "--dry-run")
    assert "would remove" in r.output and "complete, not the current configuration" in r.output
    cli("gc")
    assert len([d for d in (cli.store / "ground").iterdir() if d.is_dir()]) == 1


def test_shards_then_commit(cli):
    r = cli("run", "ground", "--shard", "0/2", "-q")
    assert "partial" in r.output
    r = cli("commit", "ground", expect=1)
    assert "cannot commit ground: 2/3 units done; missing: 01" in r.output
    cli("run", "ground", "--shard", "1/2", "-q")
    r = cli("commit", "ground")
    assert "complete (3 units)" in r.output


def test_group_level_options_work_too(small_tree, tmp_path):
    r = CliRunner().invoke(
        main, ["--root", str(small_tree), "--store", str(tmp_path / "s"), "--sequences", "01", "run", "ground", "-q"]
    )
    assert r.exit_code == 0, r.output
    info = json.loads(CliRunner().invoke(main, ["--store", str(tmp_path / "s"), "inspect", "ground", "--json"]).output)
    assert list(info["units"]) == ["01"]


@pytest.mark.parametrize(
    "args, message, code",
    [
        (["run", "nosuchstage"], "unknown stage 'nosuchstage'", 1),
        (["run", "ground", "--set", "ground.foo=1"], "unknown parameter ground.foo", 2),
        (["run", "ground", "--shard", "3/2"], "need 0 <= i < n", 1),
        (["run", "ground", "--sequences", "42"], "sequence not found", 2),
        (["export", "ground", "--out", "x"], "ground is MISSING", 1),
    ],
)
def test_user_errors_are_one_line(cli, args, message, code):
    r = cli(*args, expect=code)
    assert message in r.output and "Traceback" not in r.output
    assert len(r.output.strip().splitlines()) == 1


def test_no_root_is_a_clear_error(tmp_path):
    r = CliRunner().invoke(main, ["status", "--store", str(tmp_path)])
    assert r.exit_code == 2 and "no dataset root" in r.output


def test_config_file_drives_the_run(small_tree, tmp_path):
    cfg = tmp_path / "c.toml"
    cfg.write_text(
        f'store = "{tmp_path / "cs"}"\n[dataset]\nroot = "{small_tree}"\nsequences = ["02"]\n'
        "[ground]\nsensor_height = 1.75\n"
    )
    r = CliRunner().invoke(main, ["run", "ground", "--config", str(cfg), "-q"])
    assert r.exit_code == 0, r.output
    info = json.loads(CliRunner().invoke(main, ["inspect", "ground", "--config", str(cfg), "--json"]).output)
    assert info["inputs"]["params"]["sensor_height"] == 1.75 and list(info["units"]) == ["02"]


def _export_ground_truth(root, out):
    """Ground-truth instances of every scan as .seg files (int32, -1 where no instance)."""
    for lab_file in sorted(root.glob("sequences/*/labels/*.label")):
        lab = np.fromfile(lab_file, dtype=np.uint32).astype(np.int64)
        inst = np.where((lab >> 16) != 0, lab >> 16, -1).astype(np.int32)
        d = out / lab_file.parent.parent.name
        d.mkdir(parents=True, exist_ok=True)
        inst.tofile(d / f"{lab_file.stem}.seg")


def test_eval_scores_a_folder_and_a_stage(cli, small_tree, tmp_path):
    pred = tmp_path / "gt_as_pred"
    _export_ground_truth(small_tree, pred)
    r = cli("eval", "--pred", str(pred), "--json")
    s = json.loads(r.output)
    assert set(s) >= {
        "s_assoc_temp",
        "iou_star",
        "s_assoc",
        "s_assoc_temp_filtered",
        "iou_star_filtered",
        "s_assoc_filtered",
        "n_gt",
    }
    assert s["s_assoc_temp"] == s["iou_star"] == s["s_assoc"] == 1.0
    assert s["n_gt"] == 3 * 6 and s["n_scans"] == 12  # 6 boxes per sequence, ids stable over its scans
    import pyarrow.parquet as pq

    table = pq.read_table(s["table"]).to_pydict()
    assert table["scope"] == ["00", "01", "02", "all"] and table["s_assoc_temp"][-1] == 1.0

    human = cli("eval", "--pred", str(pred)).output
    assert "S_assoc^temp" in human and "100.0" in human

    cli("run", "ground", "-q")
    s = json.loads(cli("eval", "--pred-stage", "ground", "--json").output)
    assert 0.0 < s["s_assoc_temp"] < 0.5  # "ground" as one segment overlaps each box only a little


def test_eval_bad_predictions(cli, small_tree, tmp_path):
    pred = tmp_path / "p"
    _export_ground_truth(small_tree, pred)
    bad = pred / "01" / "000002.seg"
    bad.write_bytes(bad.read_bytes()[:-8])
    r = cli("eval", "--pred", str(pred), expect=2)
    assert str(bad) in r.output and "predicted values for" in r.output
    bad.unlink()
    r = cli("eval", "--pred", str(pred), expect=2)
    assert str(bad) in r.output and "prediction file missing" in r.output
    r = cli("eval", expect=2)
    assert "exactly one of --pred-stage STAGE or --pred DIR" in r.output


def test_help_lists_every_stage_and_every_dataset_preset():
    from sft3d.data import presets
    from sft3d.stages import all_stages

    runner = CliRunner()
    run_help = " ".join(runner.invoke(main, ["run", "--help"]).output.split())
    assert f"STAGE is one of: {', '.join(all_stages())}." in run_help
    dataset_help = " ".join(runner.invoke(main, ["status", "--help"]).output.split()).split("--dataset TEXT")[1]
    for name in presets():
        assert name in dataset_help.split("--root")[0], name


def test_status_shows_whole_paths_on_a_narrow_terminal(small_tree, tmp_path):
    deep = tmp_path / ("a-rather-long-folder-name-" * 3) / "store"
    r = CliRunner().invoke(main, ["status", "--root", str(small_tree), "--store", str(deep)], env={"COLUMNS": "80"})
    assert r.exit_code == 0, r.output
    assert "…" not in r.output  # nothing cut
    last_cells = [line.split("│")[-2].strip() for line in r.output.splitlines() if line.startswith("│")]
    assert str(deep / "ground") in "".join(last_cells)


def test_eval_json_carries_full_precision(cli, small_tree):
    cli("run", "link", "-q")
    r = cli("eval", "--pred-stage", "link", "--json")
    s = json.loads(r.output[r.output.index("{") :])
    from sft3d.app.evaluation import run_eval
    from sft3d.app.project import Options, open_pipeline

    pipe = open_pipeline(Options(store=str(cli.store), root=str(small_tree)))
    scores = run_eval(pipe, "link", None).acc.scores()
    assert s["s_assoc_temp"] == scores["s_assoc_temp"] and s["iou_star"] == scores["iou_star"]


def test_exports_of_two_datasets_never_mix_in_one_folder(cli, small_tree, fresh_tree, tmp_path):
    out = tmp_path / "exports" / "ground"
    cli("run", "ground", "-q")
    cli("export", "ground", "--out", str(out))
    cli("export", "ground", "--out", str(out))  # the same export again: fine
    other = ["--root", str(fresh_tree), "--store", str(tmp_path / "other")]
    assert CliRunner().invoke(main, ["run", "ground", "-q", *other]).exit_code == 0
    r = CliRunner().invoke(main, ["export", "ground", "--out", str(out), *other])
    assert r.exit_code == 1
    assert r.output.strip() == (
        f"error: {out}: already holds the ground export of {small_tree.resolve()}; choose another --out "
        f"(e.g. {out}-semantickitti) or pass --force to write into it anyway"
    )
    r = CliRunner().invoke(main, ["export", "ground", "--out", str(out), "--force", *other])
    assert r.exit_code == 0, r.output


def _json(result):
    """The JSON document of a command's output (notes on stderr come first)."""
    return json.loads(result.output[result.output.index("{") :])


def test_eval_against_prints_the_ratio_to_another_labeling(cli, small_tree, tmp_path):
    cli("run", "link", "-q")
    out = tmp_path / "exports" / "link"
    cli("export", "link", "--out", str(out))
    # the pseudo-labels' own export against the pseudo-labels: 1.0× on every score
    s = _json(cli("eval", "--pred", str(out), "--against", "link", "--json"))
    assert s["pred"]["s_assoc_temp"] == s["against"]["s_assoc_temp"] > 0
    assert all(v == 1.0 for v in s["ratio"].values() if v is not None)
    assert s["ratio"]["s_assoc_temp"] == 1.0
    # ground as one segment against the pseudo-labels: the ratio of the two separate scores
    cli("run", "ground", "-q")
    ground = _json(cli("eval", "--pred-stage", "ground", "--json"))
    link = _json(cli("eval", "--pred-stage", "link", "--json"))
    c = _json(cli("eval", "--pred-stage", "ground", "--against-dir", str(out), "--json"))
    assert c["ratio"]["s_assoc_temp"] == pytest.approx(ground["s_assoc_temp"] / link["s_assoc_temp"], rel=1e-12)
    assert c["ratio"]["s_assoc_temp"] < 1.0
    human = cli("eval", "--pred-stage", "ground", "--against", "link").output
    assert "ratio" in human and f"{c['ratio']['iou_star']:.2f}×" in human
    r = cli("eval", "--pred-stage", "ground", "--against", "link", "--against-dir", str(out), expect=2)
    assert "exactly one of --against STAGE or --against-dir DIR" in r.output


def test_eval_oracle_ids_scores_the_same_segments_with_perfect_association(cli, small_tree):
    cli("run", "link", "-q")
    c = _json(cli("eval", "--pred-stage", "link", "--oracle-ids", "--json"))
    assert "oracle ids" in c["pred"]["source"] and "oracle" not in c["against"]["source"]
    # each scan's segments are kept (none merged): the per-scan score is the same
    assert c["pred"]["s_assoc"] == pytest.approx(c["against"]["s_assoc"], rel=1e-12)
    assert c["pred"]["s_assoc_temp"] >= c["against"]["s_assoc_temp"] - 1e-12
    r = cli("eval", "--pred-stage", "link", "--oracle-ids", "--against", "link", expect=2)
    assert "no --against" in r.output


# -- a command's options default to the configuration (issue 45, item 7) ------------------------------


def _synth_store(sim6_pipeline, tmp_path):
    """A copy of the shared finished sim6 store (its synth: conftest.SIM6_SETS, paper mode)."""
    import shutil

    store = tmp_path / "store"
    shutil.copytree(sim6_pipeline.store.root, store)
    return store


def test_synth_without_options_builds_what_train_trains_on(sim6, sim6_pipeline, tmp_path):
    from sft3d.app.project import Options, open_pipeline

    store = _synth_store(sim6_pipeline, tmp_path)
    agg = ("aggregate.window=3", "aggregate.stride=3")
    r = CliRunner().invoke(
        main, ["synth", "--root", str(sim6), "--store", str(store), "--json", "--set", agg[0], "--set", agg[1]]
    )
    assert r.exit_code == 0, r.output
    summary = json.loads(r.output)
    train = open_pipeline(Options(store=str(store), root=str(sim6), sets=agg))
    assert "synth" in train.closure("train")
    # the configuration's synth (scene mode, one sequence), not literals of the command's own
    assert summary["mode"] == train.params["synth"].mode == "scene"
    assert summary["n_sequences"] == train.params["synth"].n_sequences == 1
    assert summary["path"] == str(train.artifact("synth").path) and train.artifact("synth").is_complete()


def test_a_synth_table_in_the_config_file_holds_unless_an_option_says_otherwise(sim6, sim6_pipeline, tmp_path):
    from sft3d.app.project import Options, open_pipeline

    store = _synth_store(sim6_pipeline, tmp_path)
    cfg = tmp_path / "run.toml"
    # conftest.SIM6_SETS as a file: the shared store's synth artifact, already built
    cfg.write_text(
        '[aggregate]\nwindow = 3\nstride = 3\n\n[synth]\nmode = "paper"\nn_objects = 150\nlength = 6\nn_sequences = 2\n'
    )
    base = ["--root", str(sim6), "--store", str(store), "--config", str(cfg), "--json"]
    r = CliRunner().invoke(main, ["synth", *base])
    assert r.exit_code == 0, r.output
    summary = json.loads(r.output)
    assert (summary["mode"], summary["n_sequences"]) == ("paper", 2)
    assert summary["path"].endswith(sim6_pipeline.fingerprint("synth")[:12])
    # an explicit option wins over the file (and over --set, given before it): one sequence, the rest the file's
    r = CliRunner().invoke(main, ["synth", *base, "--set", "synth.n_sequences=2", "--n-sequences", "1"])
    assert r.exit_code == 0, r.output
    summary = json.loads(r.output)
    assert (summary["mode"], summary["n_sequences"]) == ("paper", 1)
    expected = open_pipeline(Options(store=str(store), root=str(sim6), config=str(cfg), sets=("synth.n_sequences=1",)))
    assert expected.params["synth"].n_objects == 150 and expected.params["synth"].length == 6
    assert summary["path"] == str(expected.artifact("synth").path)


_OPENED: list[str] = []


def _count_opens(event: str, args: tuple) -> None:
    if event == "open" and isinstance(args[0], str):
        _OPENED.append(args[0])


def test_the_config_file_is_read_once_per_command(sim6, sim6_pipeline, tmp_path):
    import sys

    store = _synth_store(sim6_pipeline, tmp_path)
    cfg = tmp_path / "run.toml"
    cfg.write_text(
        '[aggregate]\nwindow = 3\nstride = 3\n\n[synth]\nmode = "paper"\nn_objects = 150\nlength = 6\nn_sequences = 2\n'
    )
    base = ["--root", str(sim6), "--store", str(store), "--config", str(cfg)]
    sys.addaudithook(_count_opens)  # every open() of the process, as the interpreter reports it
    for args in (["synth", *base, "--out", str(tmp_path / "out")], ["run", "synth", "-q", *base], ["status", *base]):
        _OPENED.clear()
        r = CliRunner().invoke(main, args)
        assert r.exit_code == 0, r.output
        assert _OPENED.count(str(cfg)) == 1, (args[0], _OPENED.count(str(cfg)))
    _OPENED.clear()


def test_no_command_option_has_a_default_that_shadows_the_configuration():
    import click

    from sft3d.cli import ConfigOption
    from sft3d.config import stage_params

    params = stage_params()
    names = {f for cls in params.values() for f in cls.model_fields}
    config_options = 0
    for name, command in main.commands.items():
        if not any(p.name == "sets" for p in command.params):
            continue  # takes no configuration (simulate writes a dataset)
        for p in command.params:
            if isinstance(p, ConfigOption):
                stage, _, field = p.config_param.partition(".")
                assert field in params[stage].model_fields, f"sft3d {name} {p.opts[0]}: no parameter {p.config_param}"
                assert p.default is None, f"sft3d {name} {p.opts[0]}"
                config_options += 1
            elif isinstance(p, click.Option):
                spelled = {o.lstrip("-").replace("-", "_") for o in p.opts} | {p.name}
                if spelled & names:  # an option named like a parameter must leave it to the configuration
                    assert p.default is None, (
                        f"sft3d {name} {p.opts[0]} defaults to {p.default!r}: make it a config_option "
                        f"of {sorted(spelled & names)}"
                    )
    assert (
        config_options == 9
    )  # synth: mode, n_objects, n_sequences, length, seed; train: preset, steps, device; infer: device
    with pytest.raises(TypeError, match="no default of its own"):
        ConfigOption(["--mode"], config_param="synth.mode", default="paper")
