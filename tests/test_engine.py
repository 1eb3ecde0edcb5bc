"""The engine on LiDAR-free stages: fingerprints, resume, shards, status causes, locks, gc, executors."""

from __future__ import annotations

import threading

import numpy as np
import pytest
from conftest import output_files
from toy_stages import DoubleParams, SourceParams, SourceStage, toy_dataset, toy_stages

from sft3d.errors import PipelineError
from sft3d.pipeline import ExecutorSpec, Pipeline, Shard, Store
from sft3d.pipeline.fingerprint import canonical_json, fingerprint
from sft3d.pipeline.progress import NullProgress


def make(tmp_path, n_items=6, source=None, double=None, stages=None, dataset=None) -> Pipeline:
    params = {"source": source or SourceParams(), "double": double or DoubleParams()}
    return Pipeline(Store(tmp_path / "store"), stages or toy_stages(), params, dataset or toy_dataset(n_items))


def test_canonical_json_ignores_key_order_and_tuples():
    assert canonical_json({"b": (1, 2), "a": 1.5}) == canonical_json({"a": 1.5, "b": [1, 2]}) == '{"a":1.5,"b":[1,2]}'
    assert fingerprint({"a": 1}) != fingerprint({"a": 2})
    with pytest.raises(ValueError):
        canonical_json({"a": float("nan")})


def test_fingerprint_changes_with_params_code_upstream_and_dataset(tmp_path):
    base = make(tmp_path)
    same = make(tmp_path)
    assert base.fingerprint("source") == same.fingerprint("source")
    assert base.fingerprint("double") == same.fingerprint("double")

    scaled = make(tmp_path, source=SourceParams(scale=2.0))
    assert scaled.fingerprint("source") != base.fingerprint("source")
    # the downstream stage changes through its upstream fingerprint alone
    assert scaled.fingerprint("double") != base.fingerprint("double")

    factor = make(tmp_path, double=DoubleParams(factor=3))
    assert factor.fingerprint("source") == base.fingerprint("source")
    assert factor.fingerprint("double") != base.fingerprint("double")

    class SourceV2(SourceStage):
        code_version = 2

    bumped = make(tmp_path, stages={**toy_stages(), "source": SourceV2()})
    assert bumped.fingerprint("source") != base.fingerprint("source")

    other_data = make(tmp_path, n_items=7)
    assert other_data.fingerprint("source") != base.fingerprint("source")


def test_run_runs_upstream_first_then_is_fresh(tmp_path):
    pipe = make(tmp_path)
    assert pipe.run("double") == {"source": "ran", "double": "ran"}
    src, dbl = pipe.artifact("source"), pipe.artifact("double")
    assert src.is_complete() and dbl.is_complete()
    # 6 items → source units i00..i05, double groups g0 (items 0-2) and g1 (items 3-5)
    assert (dbl.unit_dir("g1/part") / "total.txt").read_text() == f"{2 * (3 + 4 + 5) * 4950:.6f}\n"
    manifest = src.manifest()
    assert manifest["n_units"] == 6 and manifest["summary"]["total"] == pytest.approx(15 * 4950)
    assert set(manifest["units"]) == {f"i{k:02d}" for k in range(6)}
    assert pipe.run("double") == {"source": "fresh", "double": "fresh"}


def test_status_states_and_causes(tmp_path):
    pipe = make(tmp_path)
    assert [s.label() for s in pipe.status()] == ["MISSING", "MISSING"]

    pipe.run("source", shard=Shard(0, 3))
    st = pipe.status_of("source")
    assert st.label() == "PARTIAL 2/6"

    pipe.run("double")
    assert [s.label() for s in pipe.status()] == ["FRESH", "FRESH"]

    changed = make(tmp_path, source=SourceParams(scale=2.0))
    src, dbl = changed.status()
    assert src.state == "STALE" and src.causes == ["source.scale: 1.0 → 2.0"]
    assert dbl.state == "STALE" and dbl.causes == ["upstream source changed"]

    class SourceV2(SourceStage):
        code_version = 2

    bumped = make(tmp_path, stages={**toy_stages(), "source": SourceV2()})
    assert bumped.status_of("source").causes == ["code version 1 → 2"]


@pytest.mark.parametrize("n", [1, 2, 3, 4, 7])
def test_shards_partition_the_units_exactly(n):
    units = [f"u{k:03d}" for k in range(20)]
    slices = [Shard(i, n).select(units) for i in range(n)]
    flat = [u for s in slices for u in s]
    assert sorted(flat) == sorted(units) and len(flat) == len(set(flat))
    assert slices == [Shard(i, n).select(list(reversed(units))) for i in range(n)]  # order-independent


def test_shard_parse_errors():
    assert Shard.parse("2/5") == Shard(2, 5)
    for bad in ("5/5", "-1/3", "a/b", "3"):
        with pytest.raises(PipelineError):
            Shard.parse(bad)


def test_sharded_runs_then_commit(tmp_path):
    pipe = make(tmp_path)
    assert pipe.run("source", shard=Shard(0, 2)) == {"source": "partial"}
    assert not pipe.artifact("source").is_complete()
    with pytest.raises(PipelineError, match="3/6 units done"):
        pipe.commit("source")
    with pytest.raises(PipelineError, match="upstream 'source' of 'double' is PARTIAL 3/6"):
        pipe.run("double", shard=Shard(0, 2))
    assert pipe.run("source", shard=Shard(1, 2)) == {"source": "ran"}  # the last shard completes it
    manifest = pipe.commit("source")
    assert manifest["n_units"] == 6
    clean = make(tmp_path / "clean")
    clean.run("source")
    assert output_files(pipe.artifact("source").path) == output_files(clean.artifact("source").path)


def test_failed_unit_leaves_nothing_partial(tmp_path):
    pipe = make(tmp_path, source=SourceParams(fail_on="i03"))
    with pytest.raises(RuntimeError, match="failing on i03"):
        pipe.run("source")
    art = pipe.artifact("source")
    assert not art.is_complete()
    assert not art.unit_dir("i03").exists()
    assert list((art.path / ".tmp").iterdir()) == []
    assert {"i00", "i01", "i02"} <= set(art.done_units([f"i{k:02d}" for k in range(6)]))


def test_resume_redoes_only_missing_units_and_ignores_leftover_temporaries(tmp_path):
    pipe = make(tmp_path)
    pipe.run("source", shard=Shard(0, 2))
    art = pipe.artifact("source")
    first_shard = ("i00", "i02", "i04")
    stamp = {u: (art.unit_dir(u) / "unit.json").stat().st_mtime_ns for u in first_shard}
    # a unit that a killed run had half written
    junk = art.path / ".tmp" / "i01-999999-deadbeef"
    junk.mkdir(parents=True)
    (junk / "values.npy").write_bytes(b"garbage")
    assert pipe.run("source") == {"source": "ran"}
    # the first shard's units were kept, not redone
    assert {u: (art.unit_dir(u) / "unit.json").stat().st_mtime_ns for u in first_shard} == stamp
    assert np.load(art.unit_dir("i01") / "values.npy").sum() == pytest.approx(4950)
    clean = make(tmp_path / "clean")
    clean.run("source")
    assert output_files(art.path) == output_files(clean.artifact("source").path)


def test_second_run_waits_for_a_unit_locked_by_another_and_takes_over_when_it_dies(tmp_path):
    pipe = make(tmp_path, source=SourceParams(delay_s=0.05))
    art = pipe.artifact("source")
    art.begin(pipe.fingerprint_inputs("source"))
    other = art.lock("i02")
    assert other.try_acquire()  # "another run" is computing i02
    errors = []
    waiting = threading.Event()

    class Watch(NullProgress):
        def message(self, text):
            if "waiting for 1 unit(s)" in text:
                waiting.set()

    t = threading.Thread(target=lambda: _run_catching(pipe, errors, Watch()))
    t.start()
    # no sleep-and-hope: the run says it is waiting once it has done everything else
    assert waiting.wait(20), "the run must wait for the locked unit instead of finishing without it"
    assert t.is_alive() and len(art.done_units([f"i{k:02d}" for k in range(6)])) == 5
    assert not art.is_unit_done("i02") and not art.is_complete()
    other.release()  # the other run died without finishing i02
    t.join(20)
    assert not t.is_alive() and not errors
    assert art.is_unit_done("i02") and art.is_complete()


def _run_catching(pipe, errors, progress=None):
    try:
        pipe.run("source", progress=progress)
    except Exception as e:  # pragma: no cover - reported by the assertion
        errors.append(e)


def test_gc_removes_other_fingerprints_and_abandoned_temporaries(tmp_path):
    make(tmp_path, source=SourceParams(scale=3.0)).run("source")
    pipe = make(tmp_path)
    pipe.run("source")
    art = pipe.artifact("source")
    junk = art.path / ".tmp" / "i01-999999-deadbeef"
    junk.mkdir(parents=True)
    found = pipe.gc(dry_run=True)
    reasons = sorted(item.why for item in found)
    assert reasons == ["abandoned temporary unit", "complete, not the current configuration"]
    assert junk.exists()
    pipe.gc(dry_run=False)
    assert not junk.exists()
    assert [a.fp for a in pipe.store.artifacts("source")] == [art.fp]
    assert art.is_complete()


def test_local_process_executor_gives_identical_outputs(tmp_path):
    serial = make(tmp_path / "a")
    serial.run("double")
    local = make(tmp_path / "b")
    local.run("double", ExecutorSpec(kind="local", jobs=2))
    for stage in ("source", "double"):
        assert output_files(serial.artifact(stage).path) == output_files(local.artifact(stage).path)
    import os

    pids = {local.artifact("source").unit_record(f"i{k:02d}")["timing"]["pid"] for k in range(6)}
    assert serial.artifact("source").unit_record("i00")["timing"]["pid"] == os.getpid()  # serial: in-process
    assert os.getpid() not in pids and 1 <= len(pids) <= 2  # local: in (at most 2) worker processes


def test_executor_spec_validation():
    from sft3d.errors import ConfigError

    assert ExecutorSpec.from_options(None, 1, None).kind == "serial"
    assert ExecutorSpec.from_options(None, 3, None).kind == "local"
    with pytest.raises(ConfigError):
        ExecutorSpec(kind="slurm")
    with pytest.raises(ConfigError):
        ExecutorSpec(kind="local", jobs=0)
    with pytest.raises(ConfigError):
        ExecutorSpec(kind="serial", address="tcp://x:1")


def test_every_stage_declares_frozen_validated_params_and_a_reader():
    from pydantic import ValidationError

    from sft3d.pipeline.stage import Reader
    from sft3d.stages import all_stages

    for name, st in all_stages().items():
        p = st.Params()
        with pytest.raises(ValidationError):
            p.__setattr__(next(iter(type(p).model_fields)), None)
        with pytest.raises(ValidationError):
            st.Params(not_a_parameter=1)
        assert issubclass(st.Reader, Reader) and st.Reader is not Reader, name


def test_work_dir_survives_the_unit_commit_resume_and_gc(tmp_path):
    pipe = make(tmp_path)
    ctx = pipe.context("source")
    art = ctx.artifact
    art.begin(pipe.fingerprint_inputs("source"))
    work = ctx.work_dir("i01")
    assert work == art.path / "i01.work" and work.is_dir()
    (work / "checkpoint.pt").write_bytes(b"state")
    pipe.run("source")
    assert (work / "checkpoint.pt").read_bytes() == b"state"  # kept after the unit committed
    assert pipe.run("source") == {"source": "fresh"}
    assert pipe.gc(dry_run=False) == [] and (work / "checkpoint.pt").exists()
    assert art.unit_record("i01")["stats"]  # the work dir is not taken for a unit


def test_results_dirs_are_declared_and_left_alone_by_gc(tmp_path):
    pipe = make(tmp_path)
    pipe.run("source")
    d = pipe.store.results_dir("eval")
    (d / "x.parquet").write_bytes(b"table")
    assert pipe.store.results_dirs() == ["eval"] and "eval" not in pipe.store.stage_dirs()
    assert all("eval" not in str(p) for p, *_ in pipe.gc(dry_run=False))
    assert (d / "x.parquet").exists()
