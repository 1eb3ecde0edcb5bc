"""Pictures and inspection: files written, pixels that follow the data, stable colours, JSON that
agrees with the artifacts, rerun recordings."""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner
from PIL import Image

from sft3d.cli import main
from sft3d.viz.colors import id_colors

SETS = [
    "--set",
    "aggregate.window=3",
    "--set",
    "aggregate.stride=3",
    "--set",
    "synth.mode=paper",
    "--set",
    "synth.n_objects=100",
    "--set",
    "synth.length=6",
]


@pytest.fixture(scope="module")
def env(sim6, tmp_path_factory):
    """The CLI on the shared simulated sequence, in a store of its own (runs through the CLI)."""
    root = sim6
    store = tmp_path_factory.mktemp("store")
    runner = CliRunner()

    def cli(*args, expect=0):
        r = runner.invoke(main, [*args, "--root", str(root), "--store", str(store), *SETS])
        assert r.exit_code == expect, r.output
        return r

    cli("run", "synth", "-q")
    return cli


def _pixels(path):
    return np.asarray(Image.open(path).convert("RGB"))


def test_png_is_written_and_follows_the_data(env, tmp_path):
    a, b = tmp_path / "a.png", tmp_path / "b.png"
    env("view", "link", "--scan", "0", "--out", str(a))
    env("view", "link", "--scan", "4", "--out", str(b))
    pa, pb = _pixels(a), _pixels(b)
    assert pa.shape == pb.shape and pa.shape[0] > 200
    assert (pa != 255).any(axis=2).mean() > 0.02  # something is drawn
    assert (pa != pb).any()  # another scan, other pixels
    env("view", "link", "--scan", "4", "--out", str(tmp_path / "b2.png"))
    assert (_pixels(tmp_path / "b2.png") == pb).all()  # same data, same picture


def test_overlays_side_by_side_series_and_gif(env, tmp_path):
    env("view", "link", "--scan", "2", "--out", str(tmp_path / "plain.png"))
    env("view", "link", "--scan", "2", "--validmap", "--out", str(tmp_path / "vm.png"))
    assert (_pixels(tmp_path / "plain.png") != _pixels(tmp_path / "vm.png")).any()
    env("view", "link", "--scan", "2", "--beside-gt", "--out", str(tmp_path / "gt.png"))
    w_single = _pixels(tmp_path / "plain.png").shape[1]
    assert _pixels(tmp_path / "gt.png").shape[1] == 2 * w_single
    env("view", "link", "--scan", "0:6:2", "--out", str(tmp_path / "grid.png"))
    assert _pixels(tmp_path / "grid.png").shape[1] == 2 * w_single  # 3 panels → a 2 × 2 grid
    env("view", "link", "--scan", "0:6:2", "--out", str(tmp_path / "anim.gif"))
    gif = Image.open(tmp_path / "anim.gif")
    assert gif.n_frames == 3
    env("view", "synth", "--scan", "3", "--out", str(tmp_path / "synth.png"))
    env("view", "synth", "--scan", "3", "--boxes", "--out", str(tmp_path / "boxes.png"))
    plain, boxed = _pixels(tmp_path / "synth.png"), _pixels(tmp_path / "boxes.png")
    assert plain.shape == boxed.shape and (plain != 255).any(axis=2).mean() > 0.02
    changed = (plain != boxed).any(axis=2)
    assert 0 < changed.mean() < 0.5  # the boxes' outlines are drawn over the same picture


def test_an_id_keeps_its_colour_whatever_else_is_in_the_scan():
    a = id_colors(np.array([5, 7, 9]))
    b = id_colors(np.array([123456, 5, 2, 9]))
    np.testing.assert_array_equal(a[0], b[1])
    np.testing.assert_array_equal(a[2], b[3])
    assert not np.allclose(a[0], a[1])
    assert ((a >= 0) & (a <= 1)).all()


def test_view_errors(env, tmp_path):
    r = env("view", "link", "--scan", "0", "--boxes", "--out", str(tmp_path / "x.png"), expect=2)
    assert "applies to `sft3d view synth`" in r.output
    r = env("view", "link", "--scan", "0", expect=2)
    assert "give --out" in r.output
    r = env("view", "link", "--scan", "7", "--out", str(tmp_path / "y.png"), expect=2)
    assert "has scans 0..5" in r.output


def test_rerun_recording(env, tmp_path):
    pytest.importorskip("rerun", reason="rerun-sdk (the viz extra) is not installed")
    out = tmp_path / "rec.rrd"
    env("view", "synth", "--scan", "0:6", "--boxes", "--rrd", str(out))
    assert out.stat().st_size > 10_000


def test_inspect_json_agrees_with_the_artifacts(env):
    import pyarrow.parquet as pq

    cluster = json.loads(env("inspect", "cluster", "--json").output)
    n_rows = sum(t["rows"] for t in cluster["tables"] if t["file"] == "segments.parquet")
    assert sum(cluster["extra"]["segment_sizes"]["count"]) == n_rows == cluster["manifest"]["summary"]["n_segments"]
    link = json.loads(env("inspect", "link", "--json").output)
    assert sum(link["extra"]["tracks_per_sequence"]["tracks"]) == link["manifest"]["summary"]["n_tracks"]
    assert sum(link["extra"]["track_lengths_scans"]["count"]) == link["manifest"]["summary"]["n_tracks"]
    objects = json.loads(env("inspect", "objects", "--json").output)
    assert sum(objects["extra"]["objects_by_motion"]["count"]) == objects["manifest"]["summary"]["n_objects"]
    synth = json.loads(env("inspect", "synth", "--json").output)
    p = synth["extra"]["placements"]
    assert sum(p["accepted"]) == synth["manifest"]["summary"]["n_accepted"]
    rows = pq.read_table(synth["path"] + "/s000/placements.parquet").to_pydict()
    assert len(set(rows["instance"])) == p["accepted"][0]
    assert p["tried"][0] == p["accepted"][0] + sum(v[0] for k, v in p.items() if k.startswith("rejected: "))
    assert p["mode"] == ["paper"] and 0 < p["objects/scan"][0] <= p["max objects/scan"][0]
