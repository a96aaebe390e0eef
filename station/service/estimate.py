"""How long a running job has left, from its own progress reports.

A job's stage reports ``progress(fraction, message)`` (:mod:`pipeline.progress`), with the
fraction growing about evenly with time (each stage gives its parts their measured shares).  The
estimate is the pace of those reports: from the first report that moved the fraction above where
it started (what came before -- a worker importing its libraries, reading the inputs -- is spent
and says nothing about the work left) to the newest,

    seconds left = (t - t0) * (1 - f) / (f - f0)

with (t0, f0) that first report and (t, f) the newest.  No estimate until the pace is known: the
fraction moved by 2 % and a second has passed since t0.  Nothing here is a guess of how long a
kind of job takes: a slower machine, a bigger scan or a busy host shows in the pace itself.

The job row keeps the estimate as ``expected_end_at`` (UTC, when the job should be done); the API
says ``seconds_left`` from it at the moment it answers, so a figure read between two reports
still counts down.
"""

from __future__ import annotations

import datetime as dt
import time
from collections.abc import Callable

MIN_FRACTION = 0.02  # the fraction the pace is measured over before it is trusted
MIN_SECONDS = 1.0  # and the time


class Pace:
    """The estimate of one run of a job (a retried attempt starts a new one).

    Args:
        clock: monotonic seconds (``time.monotonic``; a test passes its own).
    """

    def __init__(self, clock: Callable[[], float] = time.monotonic):
        self._clock = clock
        self._first: tuple[float, float] | None = None  # (t0, f0)
        self._start_fraction: float | None = None

    def update(self, fraction: float) -> float | None:
        """Record a report of ``fraction`` (0..1) now; returns the seconds left, or None while the
        pace is not known yet (and once the job is done)."""
        now = self._clock()
        f = min(max(float(fraction), 0.0), 1.0)
        if self._start_fraction is None:
            self._start_fraction = f
            return None
        if self._first is None:
            if f <= self._start_fraction:
                return None
            self._first = (now, f)
            return None
        t0, f0 = self._first
        if f >= 1.0 or f - f0 < MIN_FRACTION or now - t0 < MIN_SECONDS:
            return None
        return (now - t0) * (1.0 - f) / (f - f0)


def end_at(seconds_left: float | None, now: dt.datetime) -> dt.datetime | None:
    """When a job with ``seconds_left`` (None: not known) should be done, seen at ``now``."""
    return None if seconds_left is None else now + dt.timedelta(seconds=seconds_left)


def seconds_until(expected_end_at: dt.datetime | None, now: dt.datetime) -> float | None:
    """Seconds from ``now`` to ``expected_end_at`` (0 once it has passed), None if not known."""
    if expected_end_at is None:
        return None
    return max(0.0, (expected_end_at - now).total_seconds())
