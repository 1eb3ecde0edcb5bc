"""Where units run: in this process, in local worker processes, or on a Dask or Ray cluster.

Local processes go through joblib's loky backend, Dask and Ray through their own task APIs with one
task per free worker (Ray's joblib backend cannot yield results as they finish; Dask's dispatches
tasks ahead of free workers, so their units' locks were taken early); the engine sees one interface:
an unordered map.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import functools
import gc
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from typing import Any

from ..errors import ConfigError

KINDS = ("serial", "local", "dask", "ray")

# Numba (fast_hdbscan) and BLAS threads oversubscribe the cores when every worker starts its own
# pool; one thread per worker process is what the benchmarks measured fastest.
_WORKER_ENV = {"NUMBA_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


@dataclass(frozen=True)
class ExecutorSpec:
    kind: str = "serial"
    jobs: int = 1
    address: str | None = None

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ConfigError(f"unknown executor {self.kind!r} (choose from {', '.join(KINDS)})")
        if self.jobs < 1:
            raise ConfigError(f"-j/--jobs must be at least 1, got {self.jobs}")
        if self.address and self.kind not in ("dask", "ray"):
            raise ConfigError(f"--address only applies to the dask and ray executors, not {self.kind!r}")

    @classmethod
    def from_options(cls, kind: str | None, jobs: int, address: str | None) -> ExecutorSpec:
        if kind is None:
            kind = "local" if jobs > 1 else "serial"
        return cls(kind=kind, jobs=jobs, address=address)

    def describe(self) -> str:
        if self.kind == "serial":
            return "serial"
        if self.kind == "local":
            return f"local ({self.jobs} processes)"
        return f"{self.kind} ({self.address or f'local cluster, {self.jobs} workers'})"


PARENT_POLL_S = 0.2
_watched_parent: int | None = None


def die_with_parent() -> None:
    """End this worker process as soon as the process that started it is gone (once per process).

    A worker of a run killed with ``kill -9`` would otherwise go on for minutes, holding memory and
    the lock of the unit it computes; its temporary unit is left behind, as for any killed unit."""
    global _watched_parent
    if _watched_parent is not None:
        return
    _watched_parent = parent = os.getppid()

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(PARENT_POLL_S)
        os._exit(1)

    threading.Thread(target=watch, name="sft3d-die-with-parent", daemon=True).start()


def _ignore_ctrl_c() -> None:
    """Ctrl-C reaches every process of the terminal's group, and ``timeout`` or SLURM's SIGTERM every
    process of the job: the run stops its workers itself (they die with it), so a worker ignores both
    instead of dying half-way with a traceback of its own."""
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.signal(signal.SIGTERM, signal.SIG_IGN)


# loky's resource tracker, a process of its own, warns when it exits about the semaphores of workers
# that died without unregistering them, then unlinks them itself. A run stopped by Ctrl-C or SIGTERM
# stops its workers mid-unit, so under load those lines (often for a semaphore already gone) came
# after the run's one-line message. The tracker takes this process's -W options (sys.warnoptions).
QUIET_TRACKER = "ignore::UserWarning:joblib.externals.loky.backend.resource_tracker"


def quiet_loky_resource_tracker() -> None:
    """Have the resource tracker loky starts from this process skip its shutdown warnings."""
    if QUIET_TRACKER not in sys.warnoptions:
        sys.warnoptions.append(QUIET_TRACKER)


def _malloc_trim() -> Callable[[int], int] | None:
    """glibc's ``malloc_trim`` (None elsewhere, e.g. musl or macOS)."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        return libc.malloc_trim
    except (OSError, AttributeError):
        return None


_trim = _malloc_trim()

M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3  # glibc's mallopt parameter numbers
HEAP_UP_TO = 64 << 20


@functools.cache
def keep_scan_arrays_on_the_heap() -> None:
    """glibc: serve allocations up to 64 MB from the heap instead of fresh mmaps (once per process
    that runs units: the serial run's, every worker).

    glibc's mmap threshold adapts upwards only as mmapped chunks are freed, and a process that also
    frees bigger ones (zarr's and the stages' buffers) keeps it low: every buffer Patchwork++
    allocates for a 124k-point scan was then a fresh mmap, faulted in page by page — its calls ran
    15–40 % slower inside the ground stage than in a plain loop (measured, benchmarks/ground.py;
    with this threshold: 19.6–23.6 → 16.3 ms per scan). Setting the threshold stops glibc's adaptation
    of the trim threshold too, which then stays at 128 KB: the heap's free top was handed back after
    every scan and faulted in again on the next (325 minor page faults per scan inside the stage, 0 in
    the plain loop: benchmarks/ground.py's faults column), so it is raised as glibc would (twice the
    mmap threshold (docs/results/notes/benchmarks.md, "The ground stage against bare Patchwork++"). Freed
    heap still goes back to the system after each unit (``release_memory``)."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        libc.mallopt(M_MMAP_THRESHOLD, HEAP_UP_TO)
        libc.mallopt(M_TRIM_THRESHOLD, 2 * HEAP_UP_TO)
    except (OSError, AttributeError):  # not glibc: nothing to tune
        pass


def release_memory() -> None:
    """Hand the memory a finished unit freed back to the system (run in workers after each unit).

    glibc keeps freed heap pages mapped, so a worker that computed one big unit keeps most of its
    peak RSS although nothing uses it (measured, a 120-scan simulated sequence: an aggregate
    window's worker 294 → 160 MB, a cluster window's 604 → 418 MB after this), memory the other
    processes of the machine could use."""
    gc.collect()
    if _trim is not None:
        _trim(0)


# loky stops a worker whose RSS, after a task, is more than 300 MB above its RSS after its first
# task, calls it a memory leak, starts another (which imports everything again) and warns "A worker
# stopped while some jobs were given to the executor". A pipeline worker's first task is often a
# light one (ground) and later ones bring numba, scikit-learn and their compiled code (a cluster
# window: +330 MB that stay, the same after every further window): growth, not a leak. Workers
# allow this much instead (loky has no public setting for it).
LOKY_GROWTH_ALLOWED = 2 << 30


def _allow_loky_growth() -> None:
    pe = sys.modules.get("joblib.externals.loky.process_executor")  # imported in loky workers only
    if pe is not None and getattr(pe, "_MAX_MEMORY_LEAK_SIZE", None) is not None:
        setattr(pe, "_MAX_MEMORY_LEAK_SIZE", max(pe._MAX_MEMORY_LEAK_SIZE, LOKY_GROWTH_ALLOWED))  # noqa: B010


def _with_worker_env(fn: Callable[[Any], Any], task: Any) -> Any:
    for k, v in _WORKER_ENV.items():
        os.environ.setdefault(k, v)
    die_with_parent()
    _ignore_ctrl_c()
    _allow_loky_growth()
    keep_scan_arrays_on_the_heap()
    try:
        return fn(task)
    finally:
        release_memory()


@functools.cache
def one_blas_thread() -> None:
    """numpy's BLAS (OpenBLAS) on one thread in this process from now on, as in a worker (joblib
    starts loky workers so); torch's own threads are not touched.

    Every matrix product of the stages is skinny — (N, 3) points times a (3, 3) rotation — and a
    second BLAS thread only costs: ``to_frame`` of a scan is several times faster on one (the same
    bits), and an idle BLAS thread spins for a while after each call, on a core torch's threads want."""
    from threadpoolctl import threadpool_limits

    threadpool_limits(limits=1, user_api="blas")


def map_here(fn: Callable[[Any], Any], tasks: Iterable[Any]) -> Iterator[Any]:
    """The serial map: the tasks one after the other in this process (tuned as a worker would be)."""
    keep_scan_arrays_on_the_heap()
    one_blas_thread()
    return (fn(t) for t in tasks)


def _in_flight(
    tasks: Iterable[Any],
    slots: int,
    submit: Callable[[Any], Any],
    first_done: Callable[[list], tuple[Any, list]],
    result: Callable[[Any], Any],
    cancel: Callable[[Any], None],
) -> Iterator[Any]:
    """Keep at most ``slots`` tasks running and yield each result as it finishes.

    Tasks are pulled lazily, one free slot at a time, so the caller's per-task work (taking the
    unit's lock) happens only when a task is really about to run. ``first_done(pending)`` blocks
    until one handle is done: (that handle, the others); ``result`` re-raises a task's exception,
    after which the tasks still in flight are cancelled."""
    pending: list = []
    it = iter(tasks)
    exhausted = False
    while True:
        while not exhausted and len(pending) < slots:
            try:
                pending.append(submit(next(it)))
            except StopIteration:
                exhausted = True
        if not pending:
            return
        done, pending = first_done(pending)
        try:
            yield result(done)
        except BaseException:
            for handle in pending:
                cancel(handle)
            raise


@contextlib.contextmanager
def _dask_map(spec: ExecutorSpec) -> Iterator[Callable[[Callable[[Any], Any], Iterable[Any]], Iterator[Any]]]:
    """Dask futures directly, one task per free worker thread, the unit function broadcast to every
    worker once per map (joblib's dask backend dispatched tasks ahead of free workers and scattered
    the stage's function, like any argument over 1 kB, to a single worker)."""
    try:
        from dask.distributed import Client, LocalCluster, wait
    except ImportError as e:  # pragma: no cover - depends on the optional extra
        raise ConfigError("the dask executor needs the 'cluster' extra: pip install 'sft3d[cluster]'") from e

    cluster = None
    if spec.address:
        client = Client(spec.address)
    else:
        import dask

        # Dask starts its workers with MALLOC_TRIM_THRESHOLD_=65536, which also switches off glibc's
        # adaptive mmap threshold: every array over 128 kB is then mmapped and faulted in afresh
        # (a cluster window ran 50 % slower than in a plain process: docs/results/notes/benchmarks.md). Workers hand memory
        # back after each unit instead (release_memory).
        spawn_env = dict(dask.config.get("distributed.nanny.pre-spawn-environ", {}))
        spawn_env.pop("MALLOC_TRIM_THRESHOLD_", None)
        with dask.config.set({"distributed.nanny.pre-spawn-environ": spawn_env}):
            cluster = LocalCluster(
                n_workers=spec.jobs,
                threads_per_worker=1,
                processes=True,
                dashboard_address=None,
                env=dict(_WORKER_ENV),
            )
        client = Client(cluster)
    slots = max(1, sum(client.nthreads().values()))

    def first_done(pending: list) -> tuple[Any, list]:
        done = wait(pending, return_when="FIRST_COMPLETED").done
        first = next(f for f in pending if f in done)
        return first, [f for f in pending if f is not first]

    def map_unordered(fn: Callable[[Any], Any], tasks: Iterable[Any]) -> Iterator[Any]:
        [fn_on_workers] = client.scatter([fn], broadcast=True, hash=False)
        return _in_flight(
            tasks,
            slots,
            lambda t: client.submit(_with_worker_env, fn_on_workers, t, pure=False),
            first_done,
            lambda f: f.result(),
            lambda f: f.cancel(),
        )

    try:
        yield map_unordered
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


@contextlib.contextmanager
def _ray_map(spec: ExecutorSpec) -> Iterator[Callable[[Callable[[Any], Any], Iterable[Any]], Iterator[Any]]]:
    """Ray directly: its joblib backend cannot return results as they finish, which progress needs."""
    try:
        import ray
    except ImportError as e:  # pragma: no cover - depends on the optional extra
        raise ConfigError("the ray executor needs the 'cluster' extra: pip install 'sft3d[cluster]'") from e

    started = False
    if not ray.is_initialized():
        if spec.address:
            ray.init(address=spec.address, log_to_driver=False)
        else:
            ray.init(
                num_cpus=spec.jobs,
                include_dashboard=False,
                log_to_driver=False,
                runtime_env={"env_vars": dict(_WORKER_ENV)},
            )
        started = True
    slots = max(1, int(ray.cluster_resources().get("CPU", spec.jobs)))
    remote = ray.remote(num_cpus=1)(_with_worker_env)

    def first_done(pending: list) -> tuple[Any, list]:
        ready, rest = ray.wait(pending, num_returns=1)
        return ready[0], rest

    def result(ref: Any) -> Any:
        try:
            return ray.get(ref)
        except ray.exceptions.RayTaskError as err:
            cause = getattr(err, "cause", None)
            raise (cause if isinstance(cause, BaseException) else err) from None

    def map_unordered(fn: Callable[[Any], Any], tasks: Iterable[Any]) -> Iterator[Any]:
        return _in_flight(tasks, slots, lambda t: remote.remote(fn, t), first_done, result, ray.cancel)

    try:
        yield map_unordered
    finally:
        if started:
            ray.shutdown()


@contextlib.contextmanager
def executor(spec: ExecutorSpec) -> Iterator[Callable[[Callable[[Any], Any], Iterable[Any]], Iterator[Any]]]:
    """Context manager yielding ``map_unordered(fn, tasks)`` that yields results as they finish.

    ``fn`` and the tasks must be picklable for every kind but ``serial``. An exception raised by a
    task is re-raised in the caller with its original type.
    """
    if spec.kind == "serial":
        yield map_here
        return

    if spec.kind in ("ray", "dask"):
        with (_ray_map if spec.kind == "ray" else _dask_map)(spec) as map_unordered:
            yield map_unordered
        return

    import joblib

    quiet_loky_resource_tracker()
    with joblib.parallel_config(backend="loky", inner_max_num_threads=1):

        def map_unordered(fn: Callable[[Any], Any], tasks: Iterable[Any]) -> Iterator[Any]:
            par = joblib.Parallel(n_jobs=spec.jobs, return_as="generator_unordered")
            return iter(par(joblib.delayed(_with_worker_env)(fn, t) for t in tasks))

        yield map_unordered
