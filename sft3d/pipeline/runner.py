"""The engine: fingerprints, running units (resumable, lock-protected, on any executor), commit, status, gc."""

from __future__ import annotations

import contextlib
import os
import resource
import shutil
import socket
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

from ..errors import PipelineError
from .executors import ExecutorSpec, executor, map_here
from .fingerprint import fingerprint, to_jsonable
from .freshness import INPUTS, UPSTREAM, Staleness, UpstreamState, stale_units
from .inputs import SeenDigests, digest_inputs, recording
from .progress import NullProgress, Progress
from .safefs import UnsafePathError, check_inside, remove_tree
from .stage import DatasetRef, Stage, StageContext
from .store import (
    FINGERPRINT,
    STAGE_MARKER,
    STORE_MARKER,
    TMP,
    Artifact,
    Store,
    check_unit_name,
    dir_size,
    is_store,
    made_by_engine,
    use_lock,
)
from .verify import ArtifactCheck, check_artifact

LOCK_POLL_S = 0.5
# an executor: map_unordered(fn, tasks) yields fn(task) for each task as they finish
MapUnordered = Callable[[Callable[[Any], Any], Iterable[Any]], Iterator[Any]]


@dataclass(frozen=True)
class Shard:
    """Slice ``index`` of ``count`` (0-based): units ``index, index+count, ...`` of the sorted unit list."""

    index: int
    count: int

    @classmethod
    def parse(cls, text: str) -> Shard:
        try:
            i, n = (int(x) for x in text.split("/"))
        except ValueError:
            raise PipelineError(f"--shard {text!r}: expected i/n, e.g. 0/8") from None
        if n < 1 or not 0 <= i < n:
            raise PipelineError(f"--shard {text!r}: need 0 <= i < n")
        return cls(i, n)

    def select(self, units: list[str]) -> list[str]:
        return sorted(units)[self.index :: self.count]


@dataclass
class UnitTask:
    stage: Stage
    ctx: StageContext
    unit: str


def execute_unit(task: UnitTask) -> dict:
    """Run one unit into a temporary directory and rename it into place (runs in a worker).

    The process that computes a unit holds its lock from the check that it is not done until after
    the commit, so a unit is only ever committed under its lock, whoever dispatched it (a worker
    whose run was killed dies with it, see executors.die_with_parent). ``{"busy": True}``: another
    process holds the lock."""
    art = task.ctx.artifact
    lk = art.lock(task.unit)
    if not lk.try_acquire():
        return {"unit": task.unit, "busy": True}
    try:
        if art.is_unit_done(task.unit):
            return {"unit": task.unit, "record": art.unit_record(task.unit), "computed": False}
        return _compute_and_commit(task, art)
    except OSError as e:
        # a write that fails on a descriptor (a full disk on os.write / close) names no file: name
        # where the unit was being written, so the one line says which disk filled up
        if e.filename is None:
            e.filename = str(art.path / TMP)
        raise
    finally:
        lk.release()


def _compute_and_commit(task: UnitTask, art: Artifact) -> dict:
    tmp = art.new_tmp_dir(task.unit)
    t0, c0 = time.perf_counter(), time.process_time()
    try:
        with recording() as reads:
            stats = task.stage.run_unit(task.ctx, task.unit, tmp)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    t_inputs = time.perf_counter()
    # what the unit stands on, so that an edited input or a recomputed upstream unit makes it stale
    provenance = {
        INPUTS: digest_inputs(reads),
        UPSTREAM: UpstreamState({k: a for k, a in task.ctx.upstream.items()}).digests(task.unit),
    }
    inputs_s = time.perf_counter() - t_inputs
    stats = dict(stats or {})
    stage_timing = stats.pop("timing", {})  # timings a stage measured inside its unit
    record = {
        "unit": task.unit,
        "stats": to_jsonable(stats),
        "timing": {
            "wall_s": round(time.perf_counter() - t0, 4),
            "cpu_s": round(time.process_time() - c0, 4),
            # ru_maxrss is the worker's peak so far (KiB on Linux), not this unit's alone.
            "worker_peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
            # the machine's 1-minute load average when the unit ended, beside its core count: a timing
            # taken while other work ran (load well above what the unit itself uses) is not an idle one
            "load_1min": round(os.getloadavg()[0], 2),
            "cpu_count": os.cpu_count(),
            "host": socket.gethostname(),
            "pid": os.getpid(),
            "inputs_digest_s": round(inputs_s, 4),
            **to_jsonable(stage_timing),
        },
        **provenance,
    }
    computed = art.commit_unit(tmp, task.unit, record)
    return {"unit": task.unit, "record": art.unit_record(task.unit), "computed": computed}


@dataclass
class StageStatus:
    stage: str
    state: str  # FRESH | CORRUPT | PARTIAL | STALE | MISSING
    fingerprint: str
    done: int | None = None
    total: int | None = None
    causes: list[str] = field(default_factory=list)
    path: str = ""

    def label(self) -> str:
        if self.state == "PARTIAL":
            return f"PARTIAL {self.done}/{self.total if self.total is not None else '?'}"
        return self.state


def diff_causes(old: dict, new: dict) -> list[str]:
    """Why ``old`` fingerprint inputs differ from ``new``, one readable line per difference."""
    causes = []
    if old.get("code_version") != new.get("code_version"):
        causes.append(f"code version {old.get('code_version')} → {new.get('code_version')}")
    op, np_ = old.get("params", {}), new.get("params", {})
    for k in sorted(set(op) | set(np_)):
        if op.get(k, "<unset>") != np_.get(k, "<unset>"):
            causes.append(f"{new.get('stage')}.{k}: {op.get(k, '<unset>')} → {np_.get(k, '<unset>')}")
    ou, nu = old.get("upstream", {}), new.get("upstream", {})
    for k in sorted(set(ou) | set(nu)):
        if ou.get(k) != nu.get(k):
            causes.append(f"upstream {k} changed")
    od, nd = old.get("dataset", {}), new.get("dataset", {})
    for k in sorted(set(od) | set(nd)):
        if od.get(k) != nd.get(k):
            causes.append(f"dataset {k}: {od.get(k)} → {nd.get(k)}")
    return causes or ["fingerprint differs"]


def fingerprinted_params(params: Any) -> Any:
    """The parameters that decide a stage's output. A Params class may name fields that only say where
    to find an input whose content is fingerprinted otherwise (``UNFINGERPRINTED``, e.g. a model's
    folder beside its digest): moving the input must not make the artifact stale; fields added
    after artifacts were made, at the value that changes nothing (``NEUTRAL_DEFAULTS``); and fields
    deleted since artifacts were made (``RETIRED``)."""
    doc = to_jsonable(params)
    for name in getattr(type(params), "UNFINGERPRINTED", ()):
        if isinstance(doc, dict):
            doc.pop(name, None)
    # parameters added later whose value here reproduces the earlier code (``NEUTRAL_DEFAULTS``: name →
    # value): left out at that value, so the artifacts made before they existed stay current
    for name, value in getattr(type(params), "NEUTRAL_DEFAULTS", {}).items():
        if isinstance(doc, dict) and doc.get(name) == value:
            doc.pop(name)
    # parameters deleted later (``RETIRED``: name → the value the code still computes, the deleted
    # field's default): put back at that value, so the artifacts made while they existed stay current
    retired = getattr(type(params), "RETIRED", {})
    if isinstance(doc, dict) and retired:
        doc = {**to_jsonable(retired), **doc}
    return doc


class Pipeline:
    """A set of stages over one dataset, with resolved parameters, on one store."""

    def __init__(
        self,
        store: Store,
        stages: dict[str, Stage],
        params: dict[str, Any],
        dataset: DatasetRef,
        versions: dict[str, str] | None = None,
    ):
        self.store = store
        self.stages = stages
        self.params = params
        self.dataset = dataset
        self.versions = versions or {}
        self._fp: dict[str, str] = {}
        self._stale_memo: dict[tuple, Staleness] | None = None
        for name, st in stages.items():
            for up in st.upstream:
                if up not in stages:
                    raise PipelineError(f"stage {name!r} needs unknown upstream {up!r}")

    # --- graph and fingerprints ----------------------------------------------------------------
    def closure(self, target: str) -> list[str]:
        """``target`` and everything upstream of it, upstream first."""
        if target not in self.stages:
            raise PipelineError(f"unknown stage {target!r} (stages: {', '.join(self.order())})")
        seen: list[str] = []

        def visit(name: str, path: tuple[str, ...]) -> None:
            if name in path:
                raise PipelineError(f"stage cycle: {' → '.join(path + (name,))}")
            for up in self.stages[name].upstream:
                visit(up, path + (name,))
            if name not in seen:
                seen.append(name)

        visit(target, ())
        return seen

    def order(self) -> list[str]:
        """Every stage, each after its upstreams."""
        out: list[str] = []
        for name in self.stages:
            out.extend(n for n in self.closure(name) if n not in out)
        return out

    def fingerprint_inputs(self, name: str) -> dict:
        st = self.stages[name]
        return {
            "stage": name,
            "code_version": st.code_version,
            "params": fingerprinted_params(self.params[name]),
            "upstream": {up: self.fingerprint(up) for up in st.upstream},
            "dataset": to_jsonable(self.dataset.identity),
        }

    def fingerprint(self, name: str) -> str:
        if name not in self.stages:
            raise PipelineError(f"unknown stage {name!r} (stages: {', '.join(self.order())})")
        if name not in self._fp:
            self._fp[name] = fingerprint(self.fingerprint_inputs(name))
        return self._fp[name]

    def artifact(self, name: str) -> Artifact:
        return self.store.artifact(name, self.fingerprint(name))

    def reader(self, name: str):
        """The stage's own reader (its ``Stage.Reader``) of its current artifact."""
        return self.stages[name].Reader(self.artifact(name), self.params[name])

    def context(self, name: str) -> StageContext:
        return StageContext(
            stage=name,
            params=self.params[name],
            artifact=self.artifact(name),
            # every stage upstream (not only the direct ones), so that e.g. cluster can read ground
            upstream={up: self.artifact(up) for up in self.closure(name) if up != name},
            dataset_ref=self.dataset,
            upstream_params={up: self.params[up] for up in self.closure(name) if up != name},
            upstream_readers={up: self.stages[up].Reader for up in self.closure(name) if up != name},
        )

    def units(self, name: str, ctx: StageContext | None = None) -> list[str]:
        units = self.stages[name].units(ctx or self.context(name))
        for u in units:
            check_unit_name(u)
        if len(set(units)) != len(units):
            raise PipelineError(f"stage {name!r} declares duplicate units")
        return units

    # --- running -----------------------------------------------------------------------------
    def run(
        self,
        target: str,
        spec: ExecutorSpec = ExecutorSpec(),
        shard: Shard | None = None,
        progress: Progress | None = None,
        redo: Sequence[str] = (),
    ) -> dict[str, str]:
        """Run ``target`` and its missing upstreams (first discarding ``redo``, finished units of
        ``target`` to compute again, e.g. damaged ones). Returns ``{stage: outcome}``."""
        progress = progress or NullProgress()
        with self.using(self.closure(target)), contextlib.ExitStack() as stack:
            if redo:
                self.redo_units(target, redo)
            return self._run_closure(target, _RunExecutor(spec, stack), shard, progress)

    def _run_closure(self, target: str, pool: _RunExecutor, shard: Shard | None, progress: Progress) -> dict[str, str]:
        outcomes: dict[str, str] = {}
        for name in self.closure(target):
            art = self.artifact(name)
            if art.is_complete() and shard is not None and name != target and (stale := self.staleness(name)):
                raise PipelineError(f"upstream {name!r} of {target!r} is STALE ({stale.causes()[0]}): run {name} first")
            if art.is_complete() and not self._discard_stale(name, shard, progress):
                outcomes[name] = "fresh"
                continue
            if shard is not None and name != target:
                state = self.status_of(name).label()
                raise PipelineError(
                    f"upstream {name!r} of {target!r} is {state}: complete it first "
                    f"(run {name}, or its shards and then commit {name})"
                )
            outcomes[name] = self._run_stage(name, pool, shard, progress)
        return outcomes

    def _discard_stale(self, name: str, shard: Shard | None, progress: Progress) -> bool:
        """Discard the units of a complete stage that read edited inputs or stand on recomputed upstream
        units (those of this shard only), so that the run computes them again; whether there were any."""
        units = shard.select(self.units(name)) if shard is not None else None
        stale = self.staleness(name, units)
        if not stale:
            return False
        for line in stale.causes():
            progress.message(f"{name}: stale: {line}")
        self.redo_units(name, sorted(stale.units))
        art = self.artifact(name)
        for unit in stale.units:  # a checkpoint of a training on the old inputs must not be resumed
            art.remove_work_dir(unit)
        return True

    def staleness(self, name: str, units: list[str] | None = None, rehash: bool = False) -> Staleness:
        """The units of ``name``'s complete artifact that are no longer what their inputs make."""
        memo = self._stale_memo
        if memo is not None and (name, units is None, rehash) in memo:
            return memo[(name, units is None, rehash)]
        seen = SeenDigests(self.store.root)
        try:
            ctx = self.context(name)
            stale = stale_units(ctx.artifact, ctx.upstream, seen, units, rehash)
        finally:
            seen.save()
        if memo is not None and units is None:
            memo[(name, True, rehash)] = stale
        return stale

    def _run_stage(self, name: str, pool: _RunExecutor, shard: Shard | None, progress: Progress) -> str:
        stage = self.stages[name]
        ctx = self.context(name)
        art = ctx.artifact
        units = self.units(name, ctx)
        art.begin(self.fingerprint_inputs(name))
        selected = shard.select(units) if shard else units
        todo = [u for u in selected if not art.is_unit_done(u)]
        progress.stage_start(name, len(selected), len(selected) - len(todo), pool.describe(stage))
        if todo:
            self._run_units(stage, ctx, todo, pool.map_for(stage), progress)
        if all(art.is_unit_done(u) for u in units):
            self.commit(name)
            progress.stage_end(name, f"complete → {art.path}")
            return "ran"
        done = len(art.done_units(units))
        progress.stage_end(
            name,
            f"shard {shard.index}/{shard.count} finished; {done}/{len(units)} units done — "
            f"when every shard has finished, commit {name}",
        )
        return "partial"

    def _run_units(self, stage: Stage, ctx: StageContext, todo: list[str], map_unordered, progress: Progress) -> None:
        art = ctx.artifact
        remaining = list(todo)
        while remaining:
            busy: list[str] = []

            def tasks():
                # Units are dispatched lazily, so that concurrent runs share the work; a unit whose
                # lock another run holds is left to it (the worker takes the lock itself).
                for u in remaining:
                    if art.is_unit_done(u):
                        continue
                    if art.lock(u).is_held_elsewhere():
                        busy.append(u)
                        continue
                    yield UnitTask(stage, ctx, u)

            for res in map_unordered(execute_unit, tasks()):
                if res.get("busy"):  # taken by another run between the probe and the worker
                    busy.append(res["unit"])
                    continue
                progress.unit_done(ctx.stage, res["unit"], res["record"], res["computed"])
            remaining = self._wait_for_others(art, ctx.stage, busy, progress)

    def _wait_for_others(self, art: Artifact, stage: str, busy: list[str], progress: Progress) -> list[str]:
        """Units another run is computing: wait for it to finish them; those whose lock is free again
        without a result (the other run died) are returned to be computed here."""
        remaining = [u for u in busy if not art.is_unit_done(u)]
        for u in busy:
            if u not in remaining:
                progress.unit_done(stage, u, art.unit_record(u), False)
        if remaining:
            holder = art.lock(remaining[0]).holder()
            progress.message(f"{stage}: waiting for {len(remaining)} unit(s) being computed by another run ({holder})")
            while remaining and all(art.lock(u).is_held_elsewhere() for u in remaining):
                time.sleep(LOCK_POLL_S)
                done_now = [u for u in remaining if art.is_unit_done(u)]
                for u in done_now:
                    progress.unit_done(stage, u, art.unit_record(u), False)
                remaining = [u for u in remaining if u not in done_now]
        return remaining

    def commit(self, name: str) -> dict:
        """Write the manifest once every unit exists: from then on the stage is complete."""
        stage = self.stages[name]
        ctx = self.context(name)
        art = ctx.artifact
        units = self.units(name, ctx)
        if not art.exists():
            raise PipelineError(f"cannot commit {name}: nothing has run for its current fingerprint ({art.short})")
        missing = [u for u in units if not art.is_unit_done(u)]
        if missing:
            shown = ", ".join(missing[:8]) + (" …" if len(missing) > 8 else "")
            raise PipelineError(
                f"cannot commit {name}: {len(units) - len(missing)}/{len(units)} units done; missing: {shown}"
            )
        records = {u: art.unit_record(u) for u in units}
        unit_stats = {u: r.get("stats", {}) for u, r in records.items()}
        skipped = [s for u in units for s in unit_stats[u].get("skipped", [])]
        inputs = self.fingerprint_inputs(name)
        manifest = {
            "stage": name,
            "fingerprint": art.fp,
            "code_version": stage.code_version,
            "params": inputs["params"],
            "upstream": inputs["upstream"],
            "dataset": inputs["dataset"],
            "options": to_jsonable(self.dataset.options),
            "versions": self.versions,
            "n_units": len(units),
            "units": records,
            "skipped": skipped,
            "summary": to_jsonable(stage.summarize(ctx, unit_stats)),
            "committed": time.time(),
            "total_unit_wall_s": round(sum(r.get("timing", {}).get("wall_s", 0.0) for r in records.values()), 3),
        }
        art.write_manifest(manifest)
        return manifest

    def redo_units(self, name: str, units: Sequence[str]) -> list[str]:
        """Discard finished units of ``name`` so that the next run computes them again (the stage is
        no longer complete). Returns the units that were there. A unit another run holds is an error."""
        art = self.artifact(name)
        if not art.exists():
            return []
        known = set(self.units(name))
        unknown = [u for u in units if u not in known]
        if unknown:
            shown = ", ".join(sorted(known)[:8]) + (" …" if len(known) > 8 else "")
            raise PipelineError(f"--redo-unit {unknown[0]}: {name} has no such unit (units: {shown})")
        removed = []
        for u in dict.fromkeys(units):
            lk = art.lock(u)
            if not lk.try_acquire():
                raise PipelineError(f"--redo-unit {u}: {name} {u} is being computed by another run ({lk.holder()})")
            try:
                if art.unit_dir(u).exists():
                    art.remove_unit(u)
                    removed.append(u)
            finally:
                lk.release()
        (art.path / "manifest.json").unlink(missing_ok=True)
        return removed

    # --- status, verify and gc ---------------------------------------------------------------
    def verify(
        self, names: Sequence[str] | None = None, full: bool = True, inputs: bool = False
    ) -> list[ArtifactCheck]:
        """Check every existing artifact of ``names`` (default: every stage) of this configuration;
        ``inputs``: also hash again every file its units read outside the store (``verify --inputs``)."""
        names = list(names) if names else self.order()
        for n in names:
            if n not in self.stages:
                raise PipelineError(f"unknown stage {n!r} (stages: {', '.join(self.order())})")
        checks = []
        for n in names:
            if not self.artifact(n).exists():
                continue
            check = check_artifact(self.artifact(n), full)
            if inputs and self.artifact(n).is_complete():
                check.stale = self.staleness(n, rehash=True).units
                check.inputs_checked = True
            checks.append(check)
        return checks

    def status_of(self, name: str) -> StageStatus:
        art = self.artifact(name)
        st = StageStatus(stage=name, state="MISSING", fingerprint=art.short, path=str(art.path))
        if art.is_complete():
            check = check_artifact(art, full=False)
            if check.damaged:
                st.state = "CORRUPT"
                st.causes = [_damage_line(check)]
                return st
            st.total = st.done = (art.manifest() or {}).get("n_units")
            stale = self._stale_causes(name)
            st.state = "STALE" if stale else "FRESH"
            st.causes = stale
            return st
        if art.exists():
            st.state = "PARTIAL"
            try:
                units = self.units(name)
                st.total, st.done = len(units), len(art.done_units(units))
            except Exception:  # units may need upstream outputs that are not there yet
                st.total, st.done = None, 0
            return st
        current = self.fingerprint_inputs(name)
        same_data = [
            a
            for a in self.store.artifacts(name)
            if (doc := a.fingerprint_doc()) is not None and self.dataset.is_same_data(doc["inputs"].get("dataset", {}))
        ]
        if same_data:
            baseline = next((a for a in same_data if a.is_complete()), same_data[0])
            st.state = "STALE"
            st.causes = diff_causes(baseline.fingerprint_doc()["inputs"], current)
            st.path = str(baseline.path)
        return st

    def _stale_causes(self, name: str) -> list[str]:
        """Why a complete artifact is stale although its fingerprint is current: its own units' inputs
        or upstream units changed, or an upstream stage is stale so (it will be recomputed first)."""
        own = self.staleness(name)
        if own:
            return [*own.causes(), f"sft3d run {name} recomputes those units"]
        for up in self.closure(name)[:-1]:
            if self.artifact(up).is_complete() and (stale := self.staleness(up)):
                return [f"upstream {up} is stale: {stale.causes()[0]}"]
        return []

    def status(self) -> list[StageStatus]:
        self._stale_memo = {}  # each stage's staleness found once for the whole table
        try:
            return [self.status_of(n) for n in self.order()]
        finally:
            self._stale_memo = None

    @contextlib.contextmanager
    def using(self, names: Sequence[str]) -> Iterator[None]:
        """Hold the in-use locks of these stages' current artifacts: gc leaves them alone meanwhile."""
        with contextlib.ExitStack() as stack:
            for n in names:
                lk = self.artifact(n).use_lock()
                lk.acquire_shared()
                stack.callback(lk.release)
            yield

    def gc(self, dry_run: bool = True, also_keep: Sequence[Pipeline] = ()) -> list[GcItem]:
        """Remove what the current configuration (and the ``also_keep`` ones) does not reach: other
        fingerprints, directories the engine left without a fingerprint record, abandoned temporary
        units. Never an artifact a live run uses or whose units are being computed, and never anything
        the store did not make: gc refuses a folder that is not a store or a store holding a link where
        a stage folder would be, looks only into stage folders the store made or the configuration
        declares, never through a link, and leaves alone whatever in them it cannot prove it wrote. A
        dry run creates and writes nothing. Each item says whether it is gone (``removed``)."""
        root = self.store.root
        if not root.is_dir():
            return []
        if not is_store(root):
            raise PipelineError(
                f"{root}: not an sft3d store (no {STORE_MARKER}, which a store gets with its first artifact); "
                "gc removes nothing here — check --store"
            )
        pipes = (self, *also_keep)
        keep = {p.artifact(n).path for p in pipes for n in p.stages}
        known = {n for p in pipes for n in p.stages}
        for link in self.store.linked_stage_dirs(known):
            raise UnsafePathError(
                f"{link}: a symbolic link where a stage folder would be (sft3d never makes one); gc removes "
                "nothing — replace it with the folder it points to, or remove the link"
            )
        found: list[GcItem] = []
        for stage_name in self.store.stage_dirs(known):
            for d in sorted(x for x in (root / stage_name).iterdir() if x.is_dir() and not x.is_symlink()):
                if d in keep and (d / FINGERPRINT).exists():
                    found += self._abandoned_tmp(d, stage_name)
                elif (why := self._why_remove(d, stage_name)) is not None:
                    found.append(GcItem(d, dir_size(d), why))
        return found if dry_run else self._remove(found)

    def _why_remove(self, d: Path, stage_name: str) -> str | None:
        """Why gc may remove ``d`` (not kept by the configuration), or None when it is in use or is not
        the store's own."""
        if not (d / FINGERPRINT).exists():
            if not made_by_engine(d) or self._in_use(d, stage_name):
                return None
            return "not an artifact (no fingerprint.json): left by a run that was stopped or removed under it"
        if self._in_use(d, stage_name):
            return None
        state = "complete" if (d / "manifest.json").exists() else "partial"
        return f"{state}, not the current configuration" if stage_name in self.stages else f"{state}, unknown stage"

    @staticmethod
    def _in_use(d: Path, stage_name: str) -> bool:
        """A live run holds the directory's in-use lock, or a process computes one of its units."""
        if use_lock(d.parents[1], stage_name, d.name).is_held_elsewhere():
            return True
        return bool(Artifact(d.parents[1], stage_name, d.name).units_locked())

    def _abandoned_tmp(self, d: Path, stage_name: str) -> list[GcItem]:
        art = Artifact(self.store.root, stage_name, self.fingerprint(stage_name))
        tmp_root = check_inside(self.store.root, d / TMP, "look into temporary units")
        found = []
        if tmp_root.is_dir():
            for t in sorted(tmp_root.iterdir()):
                unit = t.name.rsplit("-", 2)[0].replace("__", "/")
                if t.is_dir() and not t.is_symlink() and not art.lock(unit).is_held_elsewhere():  # nobody writes it
                    found.append(GcItem(t, dir_size(t), "abandoned temporary unit"))
        return found

    def _remove(self, found: list[GcItem]) -> list[GcItem]:
        """Remove what gc found, each artifact while holding its in-use lock exclusively (a run that
        starts meanwhile waits, then finds it gone and starts afresh); returns every item with whether
        it is really gone (one in use since the listing, or holding files it may not delete, stays)."""
        root = self.store.root
        out = []
        for item in found:
            out.append(item._replace(removed=self._remove_one(item.path)))
        for stage_name in self.store.stage_dirs():
            sd = root / stage_name
            if sd.is_dir() and all(e.name == STAGE_MARKER and not e.is_symlink() for e in sd.iterdir()):
                remove_tree(root, sd)
        return out

    def _remove_one(self, path: Path) -> bool:
        root = self.store.root
        if path.parent.name == TMP:
            return remove_tree(root, path)
        lk = use_lock(path.parents[1], path.parent.name, path.name)
        if not lk.try_exclusive():
            return False  # a run started using it since the listing
        try:
            if Artifact(path.parents[1], path.parent.name, path.name).units_locked():
                return False
            return remove_tree(root, path)
        finally:
            lk.release()


class GcItem(NamedTuple):
    """One thing gc found: where, its size in bytes, why it may go, and (after a real gc) whether it
    is gone."""

    path: Path
    size: int
    why: str
    removed: bool = False


class _RunExecutor:
    """The executor of one run: started at the first stage that has units to compute and kept for the
    stages after it, so that a Dask or Ray cluster starts once per run, not once per stage (Ray takes
    3.5 s to start here). Stages that must run in this process (``in_process``) run serially."""

    def __init__(self, spec: ExecutorSpec, stack: contextlib.ExitStack):
        self.spec = spec
        self._stack = stack
        self._map: MapUnordered | None = None

    def describe(self, stage: Stage) -> str:
        return ExecutorSpec().describe() if stage.in_process else self.spec.describe()

    def map_for(self, stage: Stage) -> MapUnordered:
        if stage.in_process or self.spec.kind == "serial":
            return map_here
        if self._map is None:
            self._map = self._stack.enter_context(executor(self.spec))
        return self._map


def _damage_line(check: ArtifactCheck) -> str:
    """One cause line for status: which units are damaged and how to look closer."""
    units = [d.unit or "manifest" for d in check.damaged]
    first = check.damaged[0].problems[0]
    shown = ", ".join(units[:4]) + (" …" if len(units) > 4 else "")
    return f"{len(units)} damaged ({shown}: {first}); sft3d verify {check.stage}"
