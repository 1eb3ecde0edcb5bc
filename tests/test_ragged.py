"""Ragged Zarr groups: written whole or scan by scan, read whole or chunk by chunk, same values."""

from __future__ import annotations

import numpy as np
import pytest

import sft3d.io.ragged as ragged


@pytest.fixture
def small_chunks(monkeypatch):
    # small chunks so that a few hundred rows already exercise the chunked paths
    monkeypatch.setattr(ragged, "CHUNK_ROWS", 1000)
    monkeypatch.setattr(ragged, "WHOLE_READ_ROWS", 2000)


def _data(seed=0, n=40):
    rng = np.random.default_rng(seed)
    counts = rng.integers(0, 700, n).tolist()
    return (
        counts,
        [rng.integers(-5, 100, c).astype(np.int32) for c in counts],
        [rng.random((c, 4)).astype(np.float32) for c in counts],
    )


def test_writer_and_chunked_reader_round_trip(tmp_path, small_chunks):
    counts, vals, pts = _data()
    w = ragged.RaggedWriter(tmp_path / "a.zarr", counts, {"v": (np.int32, ()), "p": (np.float32, (4,))}, {"k": 1})
    for v, p in zip(vals, pts):
        w.add(v=v, p=p)
    w.close()
    g = ragged.RaggedGroup(tmp_path / "a.zarr")
    assert g.group["v"].chunks == (1000,) and g.attrs["k"] == 1
    for i in list(range(len(counts))) + list(reversed(range(len(counts)))):  # forwards, then backwards
        np.testing.assert_array_equal(g.scan("v", i), vals[i])
        np.testing.assert_array_equal(g.scan("p", i), pts[i])
    np.testing.assert_array_equal(g["v"], np.concatenate(vals))
    # the same bytes as writing the whole group at once
    ragged.write_ragged(
        tmp_path / "b.zarr",
        {"v": np.concatenate(vals), "p": np.concatenate(pts)},
        ragged.offsets_from_counts(counts),
        {"k": 1},
    )
    for name in ("v", "p", "offsets"):
        np.testing.assert_array_equal(ragged.RaggedGroup(tmp_path / "b.zarr")[name], g[name])


def test_writer_checks_what_it_is_given(tmp_path):
    w = ragged.RaggedWriter(tmp_path / "c.zarr", [3, 2], {"v": (np.int32, ())}, {})
    with pytest.raises(ValueError, match="expected 3"):
        w.add(v=np.zeros(2, np.int32))
    w.add(v=np.zeros(3, np.int32))
    with pytest.raises(ValueError, match="1 scans written, 2 declared"):
        w.close()


def test_growing_writer_needs_no_counts_up_front(tmp_path, small_chunks):
    counts, vals, _ = _data(seed=1)
    w = ragged.RaggedWriter(tmp_path / "g.zarr", None, {"v": (np.int32, ())}, {})
    for v in vals:
        w.add(v=v)
    np.testing.assert_array_equal(w.close(), ragged.offsets_from_counts(counts))
    g = ragged.RaggedGroup(tmp_path / "g.zarr")
    for i in range(len(counts)):
        np.testing.assert_array_equal(g.scan("v", i), vals[i])


def _files(root):
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.mark.parametrize("n_scans", [0, 3, 40, 80])  # no rows; one chunk; a flush before close; several
def test_as_whole_writer_writes_write_ragged_bytes(tmp_path, small_chunks, n_scans):
    # a stage that streams its rows through this writer keeps the files it wrote whole
    counts, vals, pts = _data(seed=2, n=n_scans)
    cells = [np.stack([v, -v], 1) for v in vals]
    w = ragged.RaggedWriter(
        tmp_path / "s.zarr", None, {"cell": (np.int32, (2,)), "p": (np.float32, (4,))}, {"k": 1}, as_whole=True
    )
    for c, p in zip(cells, pts):
        w.add(cell=c, p=p)
    np.testing.assert_array_equal(w.close(), ragged.offsets_from_counts(counts))
    ragged.write_ragged(
        tmp_path / "w.zarr",
        {
            "cell": np.concatenate(cells) if cells else np.zeros((0, 2), np.int32),
            "p": np.concatenate(pts) if pts else np.zeros((0, 4), np.float32),
        },
        ragged.offsets_from_counts(counts),
        {"k": 1},
    )
    streamed, whole = _files(tmp_path / "s.zarr"), _files(tmp_path / "w.zarr")
    assert sorted(streamed) == sorted(whole) and streamed == whole
    if n_scans >= 40:  # these rows flush before close (1 and 3 times)
        assert sum(counts) > ragged.FLUSH_CHUNKS * ragged.CHUNK_ROWS


def test_as_whole_writer_is_growing_only(tmp_path):
    with pytest.raises(ValueError, match="as_whole"):
        ragged.RaggedWriter(tmp_path / "x.zarr", [1], {"v": (np.int32, ())}, {}, as_whole=True)
