"""Progress over units: a rich bar with ETA on a terminal, plain log lines otherwise."""

from __future__ import annotations

import contextlib
import sys
import time
from collections.abc import Iterator
from typing import Protocol


class Progress(Protocol):
    def stage_start(self, stage: str, total: int, done: int, where: str) -> None: ...
    def unit_done(self, stage: str, unit: str, record: dict, computed: bool) -> None: ...
    def stage_end(self, stage: str, message: str) -> None: ...
    def message(self, text: str) -> None: ...


class NullProgress:
    def stage_start(self, stage, total, done, where):
        pass

    def unit_done(self, stage, unit, record, computed):
        pass

    def stage_end(self, stage, message):
        pass

    def message(self, text):
        pass


class LogProgress:
    """One line per event on stderr, for logs of batch jobs."""

    def __init__(self, stream=None):
        self.stream = stream or sys.stderr
        self._count: dict[str, list[int]] = {}
        self._t0: dict[str, float] = {}

    def _say(self, text: str) -> None:
        print(f"[{time.strftime('%H:%M:%S')}] {text}", file=self.stream, flush=True)

    def stage_start(self, stage, total, done, where):
        self._count[stage] = [done, total]
        self._t0[stage] = time.perf_counter()
        todo = total - done
        self._say(f"{stage}: {todo} of {total} units to run on {where}" + (f" ({done} already done)" if done else ""))

    def unit_done(self, stage, unit, record, computed):
        c = self._count.setdefault(stage, [0, 0])
        c[0] += 1
        wall = record.get("timing", {}).get("wall_s")
        how = f"{wall:.2f} s" if (computed and wall is not None) else "done by another run"
        self._say(f"{stage}: {unit} {how} [{c[0]}/{c[1]}]")

    def stage_end(self, stage, message):
        elapsed = time.perf_counter() - self._t0.get(stage, time.perf_counter())
        self._say(f"{stage}: {message} ({elapsed:.1f} s)")

    def message(self, text):
        self._say(text)


class RichProgress:
    """A rich progress bar per stage, with ETA; used when stderr is a terminal."""

    def __init__(self):
        from rich.console import Console
        from rich.progress import BarColumn, MofNCompleteColumn, TextColumn, TimeElapsedColumn, TimeRemainingColumn
        from rich.progress import Progress as RProgress

        self.console = Console(stderr=True)
        self._bar = RProgress(
            TextColumn("[bold]{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TimeElapsedColumn(),
            TextColumn("eta"),
            TimeRemainingColumn(),
            TextColumn("{task.fields[last]}"),
            console=self.console,
            transient=False,
        )
        self._tasks: dict[str, int] = {}
        self._started = False

    def stage_start(self, stage, total, done, where):
        if not self._started:
            self._bar.start()
            self._started = True
        self._tasks[stage] = self._bar.add_task(f"{stage} [{where}]", total=total, completed=done, last="")

    def unit_done(self, stage, unit, record, computed):
        self._bar.update(self._tasks[stage], advance=1, last=unit)

    def stage_end(self, stage, message):
        if stage in self._tasks:
            self._bar.update(self._tasks[stage], last=message)

    def message(self, text):
        self.console.print(text)

    def close(self):
        if self._started:
            self._bar.stop()
            self._started = False


def default_progress(quiet: bool = False):
    if quiet:
        return NullProgress()
    return RichProgress() if sys.stderr.isatty() else LogProgress()


@contextlib.contextmanager
def progress_for(quiet: bool = False) -> Iterator[Progress]:
    """The default progress display for this terminal, closed (bars stopped) on the way out."""
    progress = default_progress(quiet)
    try:
        yield progress
    finally:
        getattr(progress, "close", lambda: None)()
