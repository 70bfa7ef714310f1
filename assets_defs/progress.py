"""Progress inside a run, through the run's own event log: the training assets log one line per policy every
second or so ("training policy_naive[push_plate] step 40/150"), which the UI shows in the run's log and the main
job (assets_defs.run.PhaseWatch) reads back to print which policy is training, its step, and the time left.

The line is a plain `context.log.info` message, so it works the same from a run in this process, in a pool
process or launched by the UI or the daemon: nothing but the instance's event log is shared.
"""

from __future__ import annotations

import heapq
import re
import time
from typing import Callable, Iterable

PREFIX = "training "
_LINE = re.compile(r"^training (?P<asset>[\w.-]+)\[(?P<partition>[^\]]*)\] step (?P<step>\d+)/(?P<total>\d+)$")
REPORT_EVERY_S = 1.0  # at most one line per policy per second, plus its first and last step


def step_line(asset: str, partition: str, step: int, total: int) -> str:
    return f"{PREFIX}{asset}[{partition}] step {step}/{total}"


def parse_step_line(message: str | None) -> tuple[str, str, int, int] | None:
    """(asset, partition, step, total) of a step_line message, else None."""
    match = _LINE.match(message or "")
    if match is None:
        return None
    return match["asset"], match["partition"], int(match["step"]), int(match["total"])


def step_reporter(log: Callable[[str], None], asset: str, partition: str, every_s: float = REPORT_EVERY_S,
                  clock: Callable[[], float] = time.monotonic) -> Callable[[int, int], None]:
    """A training progress callback (steps done, steps in all) that logs step_line at the first and the last step
    and otherwise at most once per `every_s` seconds."""
    last = [None]

    def report(step: int, total: int) -> None:
        now = clock()
        if step in (1, total) or last[0] is None or now - last[0] >= every_s:
            last[0] = now
            log(step_line(asset, partition, step, total))

    return report


def seconds_left(in_flight: Iterable[float], queued: Iterable[float], slots: int) -> float:
    """Seconds until all work ends when `slots` workers each take the next queued run as they come free:
    `in_flight` holds the seconds left of each running run, `queued` each waiting run's seconds (list
    scheduling, in queue order)."""
    free_at = sorted(max(0.0, s) for s in in_flight)
    free_at += [0.0] * max(0, slots - len(free_at))
    heapq.heapify(free_at)
    for seconds in queued:
        heapq.heappush(free_at, heapq.heappop(free_at) + max(0.0, seconds))
    return max(free_at, default=0.0)


def duration_words(seconds: float) -> str:
    """'45 s', '3 min 05 s', '1 h 02 min'."""
    seconds = max(0, int(round(seconds)))
    if seconds < 60:
        return f"{seconds} s"
    if seconds < 3600:
        return f"{seconds // 60} min {seconds % 60:02d} s"
    return f"{seconds // 3600} h {seconds % 3600 // 60:02d} min"
