"""infer in chunks (``infer.chunk_scans``, ``infer.warmup_scans``): the id composition across chunk
boundaries on hand-made labels (sft3d/ops/chunk_ids.py), and the stage on a simulated sequence with a
real model: chunks whose warm-up reaches the first scan give the whole run's labels exactly; shorter
warm-ups keep ids across boundaries by overlap and never give one id to two objects; eval, export and
view read the chunked labels."""

from __future__ import annotations

import json

import numpy as np
import pytest

from sft3d.ops.chunk_ids import chunk_id_map, overlap_matches


def test_overlap_matches_takes_pairs_above_half_iou():
    # 10 points; local 1 = prev 5 on 4 of its 5 points (IoU 4/6), local 2 half of prev 6 (IoU 2/4 = 0.5: no)
    prev = np.array([5, 5, 5, 5, 6, 6, 6, 6, 0, 5])
    local = np.array([1, 1, 1, 1, 2, 2, 3, 3, 0, 0])
    got = overlap_matches(prev, local, np.array([5, 6]), np.array([1, 2, 3]))
    assert got == {1: 5}
    # an id left out of the free ones does not take part
    assert overlap_matches(prev, local, np.array([6]), np.array([1, 2, 3])) == {}
    # ground (0) never matches, even where both runs call the same points ground
    assert overlap_matches(np.zeros(4, int), np.zeros(4, int), np.array([0]), np.array([0])) == {}


def test_chunk_id_map_keeps_matched_ids_and_numbers_the_rest_after_every_earlier_id():
    # two shared scans (oldest first); the earlier chunks used ids 1..9 (first_fresh 10)
    prev_old = np.array([7, 7, 7, 8, 8, 0])
    local_old = np.array([2, 2, 2, 4, 4, 0])
    prev_new = np.array([7, 7, 7, 9, 9, 0])  # object 8 not seen on the last scan; 9 is new there
    local_new = np.array([2, 2, 1, 3, 3, 0])
    # warm-up gave out 1..4; the chunk's own scans add 5, 6 and hold warm-up ids 1, 2, 3 (not 4)
    lut, nxt = chunk_id_map([prev_old, prev_new], [local_old, local_new], 4, 6, np.array([1, 2, 3]), 10)
    assert lut.dtype == np.int32 and len(lut) == 7
    # the last scan first: 2 → 7 (IoU 2/3), 3 → 9 (1); then the older scan for what is left: 4 → 8
    assert lut[2] == 7 and lut[3] == 9 and lut[4] == 8
    # born in the chunk: 10, 11 in their order; then the unmatched warm-up id on own scans (1): 12
    assert lut[5] == 10 and lut[6] == 11 and lut[1] == 12
    assert lut[0] == 0 and nxt == 13


def test_chunk_id_map_never_gives_one_earlier_id_twice():
    # prev id 7 split in two halves by the chunk's run: neither half is more than half of 7's points
    prev = np.array([7, 7, 7, 7, 0])
    local = np.array([1, 1, 2, 2, 0])
    lut, nxt = chunk_id_map([prev], [local], 2, 2, np.array([1, 2]), 8)
    assert sorted(lut[1:].tolist()) == [8, 9] and nxt == 10
    # 7 on the later shared scan is taken by local 1; on the earlier scan local 2 covers 7 too: not again
    prev, older, newer = np.array([7, 7, 0]), np.array([2, 2, 0]), np.array([1, 1, 0])
    lut, _ = chunk_id_map([prev, prev], [older, newer], 2, 2, np.array([1, 2]), 8)
    assert lut[1] == 7 and lut[2] == 8


def test_chunk_id_map_with_no_shared_scans_numbers_every_id_afresh():
    lut, nxt = chunk_id_map([], [], 3, 5, np.array([2, 3]), 4)
    # born in the chunk (4, 5) first, then the warm-up ids its own scans hold (2, 3); 1 is on no written scan
    assert lut.tolist() == [0, 0, 6, 7, 4, 5] and nxt == 8


def test_chunk_id_map_checks_its_inputs():
    with pytest.raises(ValueError, match="born"):
        chunk_id_map([], [], 5, 3, np.array([]), 1)
    with pytest.raises(ValueError, match="points"):
        chunk_id_map([np.zeros(3, int)], [np.zeros(4, int)], 1, 1, np.array([]), 1)


# -- the stage ---------------------------------------------------------------------------------------
torch = pytest.importorskip("torch")

from click.testing import CliRunner  # noqa: E402
from conftest import sim_args  # noqa: E402

from sft3d.app.project import Options, open_pipeline  # noqa: E402
from sft3d.cli import main  # noqa: E402
from sft3d.io.ragged import RaggedGroup  # noqa: E402


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory):
    """An untrained tiny model (seeded): its masks are the decoder's spatial blobs, ids enough to compose."""
    from sft3d.train.model import MODEL_PRESETS, build_model
    from sft3d.train.modelfile import save_model

    torch.manual_seed(3)
    out = tmp_path_factory.mktemp("model") / "tiny"
    save_model(build_model(MODEL_PRESETS["tiny"]).eval(), out, {"preset": "tiny"})
    return out


def _infer(sim8, store, model_dir, *sets):
    """``sft3d infer`` with the model and ``sets``; the pipeline and the ``--set`` arguments of that run."""
    sets = (f"infer.model={model_dir}", *sets)
    res = CliRunner().invoke(main, [*sim_args(sim8, store, sets), "infer", "--json"])
    assert res.exit_code == 0, res.output
    return open_pipeline(Options(dataset="sim", root=str(sim8), store=str(store), sets=sets)), sets


def _labels(pipe):
    st = pipe.stages["infer"]
    return [(seq, scan, v) for seq, scan, v in st.scan_values(pipe.artifact("infer"), pipe.units("infer"))]


def _cli(sim8, pipe, sets, *args):
    res = CliRunner().invoke(main, [*sim_args(sim8, pipe.store.root, sets), *args])
    assert res.exit_code == 0, res.output
    return res.output


@pytest.fixture(scope="module")
def whole(sim8, model_dir, tmp_path_factory):
    return _infer(sim8, tmp_path_factory.mktemp("store"), model_dir)


def test_whole_sequence_is_the_default_and_keeps_its_fingerprint(whole):
    """chunk_scans 0 and warmup_scans at its neutral value leave the fingerprint as before they existed."""
    pipe, _ = whole
    params = pipe.fingerprint_inputs("infer")["params"]
    assert "chunk_scans" not in params and "warmup_scans" not in params
    assert pipe.units("infer") == ["00"]


def test_chunks_warmed_up_from_the_first_scan_equal_the_whole_run(whole, sim8, model_dir, tmp_path):
    ref_pipe, ref_sets = whole
    ref = _labels(ref_pipe)
    assert len(ref) == 8 and len(np.unique(np.concatenate([v for *_, v in ref]))) > 3
    pipe, sets = _infer(sim8, tmp_path, model_dir, "infer.chunk_scans=3", "infer.warmup_scans=8")
    # 8 scans in chunks of ≤ 3: [0, 2), [2, 5), [5, 8)
    assert pipe.units("infer") == ["00/c0000", "00/c0001", "00/c0002"]
    got = _labels(pipe)
    assert [s for _, s, _ in got] == [s for _, s, _ in ref]
    for (_, scan, a), (_, _, b) in zip(got, ref):
        assert a.dtype == b.dtype and np.array_equal(a, b), scan
    assert pipe.artifact("infer").manifest()["summary"] == ref_pipe.artifact("infer").manifest()["summary"]
    # eval reads them as the whole run's: the same scores to the bit
    args = ("eval", "--pred-stage", "infer", "--json")
    scores = [json.loads(_cli(sim8, p, s, *args)) for p, s in ((pipe, sets), (ref_pipe, ref_sets))]
    for doc in scores:  # where each table went, and the artifact it names
        doc.pop("table"), doc.pop("source")
    assert scores[0] == scores[1] and scores[0]["s_assoc"] > 0


def test_short_warmup_keeps_ids_by_overlap_and_never_reuses_one(whole, sim8, model_dir, tmp_path):
    pipe, _ = _infer(sim8, tmp_path, model_dir, "infer.chunk_scans=3", "infer.warmup_scans=1")
    art = pipe.artifact("infer")
    units = pipe.units("infer")
    raw = [RaggedGroup(art.unit_dir(u) / "labels.zarr") for u in units]
    composed = pipe.reader("infer").labels("00")
    assert composed.attrs["scans"] == [s for g in raw for s in g.attrs["scans"]]
    seen: set[int] = set()  # sequence-long ids of the chunks so far
    row = 0
    for k, g in enumerate(raw):
        ids = g.attrs["chunk"]["ids"]
        mine = [composed.scan("track", row + i) for i in range(g.n_scans)]
        # the composed labels are each chunk's own labels renamed, one to one
        local = np.concatenate([g.scan("track", i) for i in range(g.n_scans)])
        both = np.unique(np.stack([local, np.concatenate(mine)], 1), axis=0)
        assert len(np.unique(both[:, 0])) == len(both) == len(np.unique(both[:, 1]))
        glob = set(np.unique(np.concatenate(mine)).tolist()) - {0}
        if k:
            shared = RaggedGroup(art.unit_dir(units[k]) / "shared.zarr")
            assert shared.attrs["scans"] == raw[k - 1].attrs["scans"][-1:]  # a warm-up of 1: the scan before
            assert ids["born"] == int(shared.scan("track", 0).max())
            prev = composed.scan("track", row - 1)
            # an id carried over from earlier chunks is the one it covers on the shared scan (IoU > 0.5)
            carried = [(loc, gid) for loc, gid in both.tolist() if gid in seen]
            for loc, gid in carried:
                a, b = shared.scan("track", 0) == loc, prev == gid
                assert (a & b).sum() / (a | b).sum() > 0.5
            assert carried  # the blobs of one scan are mostly the next one's
            # every other id is new: above every id used before
            assert all(i > max(seen) for i in glob - seen)
        seen |= glob
        row += g.n_scans
    assert composed.n_ids == max(seen)
    assert art.manifest()["summary"]["n_ids"] == composed.n_ids
    # causality: the first chunk is the whole run's first scans, label for label
    ref = _labels(whole[0])
    for i in range(raw[0].n_scans):
        assert np.array_equal(composed.scan("track", i), ref[i][2])


def test_export_reads_chunked_labels(sim8, model_dir, tmp_path):
    pipe, sets = _infer(sim8, tmp_path / "s", model_dir, "infer.chunk_scans=3", "infer.warmup_scans=1")
    out = tmp_path / "labels"
    _cli(sim8, pipe, sets, "export", "infer", "--out", str(out))
    labels = {scan: v for _, scan, v in _labels(pipe)}
    files = sorted(out.rglob("*.seg"))
    assert len(files) == 8
    for f in files:
        assert np.array_equal(np.fromfile(f, dtype="<i4"), labels[f.stem]), f
