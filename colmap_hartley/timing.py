"""Each stage's wall-clock and CPU time and its line on the console, the progress bars, and the test
hook that stops a run where a stage starts."""

from __future__ import annotations

import logging
import os
import signal
import sys
import time
from contextlib import contextmanager
from dataclasses import dataclass, field

from tqdm import tqdm

from colmap_hartley.console import CONSOLE

logger = logging.getLogger("colmap_hartley.pipeline")
console = logging.getLogger(CONSOLE)

__all__ = ["PAUSE_AT_ENV", "StageLine", "Timings", "progress_bar"]

# For the interrupt tests: a run stops at the start of this stage and waits there for a signal.
PAUSE_AT_ENV = "COLMAP_HARTLEY_TEST_PAUSE_AT"


@dataclass
class StageLine:
    """What a stage's line on the console says besides its time (the stage sets `note`)."""

    name: str
    note: str = ""

    def text(self, seconds: float) -> str:
        return f"{self.name:<9} {self.note + ', ' if self.note else ''}{seconds:.1f} s"


@dataclass
class Timings:
    """Wall-clock and process CPU seconds (all threads) of each stage; `label` starts each stage's
    line (a scene of several)."""

    stages: dict[str, float] = field(default_factory=dict)
    cpu: dict[str, float] = field(default_factory=dict)
    start: tuple[float, float] = field(default_factory=lambda: (time.perf_counter(), time.process_time()))
    label: str = ""

    @contextmanager
    def stage(self, name: str):
        """Time the stage; when it ends without an error, its line (the `StageLine` yielded)."""
        t0, c0 = time.perf_counter(), time.process_time()
        logger.debug("stage %s", name)
        if os.environ.get(PAUSE_AT_ENV) == name:
            _pause(name)
        line = StageLine(name)
        try:
            yield line
        finally:  # a stage run once per scene adds up
            seconds = time.perf_counter() - t0
            self.stages[name] = round(self.stages.get(name, 0.0) + seconds, 3)
            self.cpu[name] = round(self.cpu.get(name, 0.0) + time.process_time() - c0, 3)
        console.info("%s%s", self.label, line.text(seconds))

    def add(self, other: Timings) -> None:
        for mine, theirs in ((self.stages, other.stages), (self.cpu, other.cpu)):
            for name, seconds in theirs.items():
                mine[name] = round(mine.get(name, 0.0) + seconds, 3)

    def set_on(self, report) -> None:
        report.timings_s = {**self.stages, "total": round(time.perf_counter() - self.start[0], 3)}
        report.cpu_s = {**self.cpu, "total": round(time.process_time() - self.start[1], 3)}


def _pause(stage: str) -> None:
    """Wait for a signal at the start of `stage` (its handler raises KeyboardInterrupt, or it kills)."""
    print(f"colmap-hartley: paused at stage {stage}", file=sys.stderr, flush=True)
    while True:
        signal.pause()


@contextmanager
def progress_bar(desc: str, unit: str, enabled: bool):
    """A tqdm bar driven by (done, total) callbacks, or no callback when progress is off."""
    if not enabled:
        yield None
        return
    bar = tqdm(desc=desc, unit=unit, leave=False)  # the stage's line replaces it

    def advance(done: int, total: int) -> None:
        bar.total = total
        bar.update(done - bar.n)

    try:
        yield advance
    finally:
        bar.close()
