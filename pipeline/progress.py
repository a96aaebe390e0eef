"""Progress of a long computation as one figure: a callback ``progress(fraction, message)``.

Every long pipeline function takes such a callback (optional): ``fraction`` in 0..1 only grows
over one call of the function and ends at 1 with its last report, ``message`` says what it is
doing in words an operator reads.  The station turns the reports into a job's progress and its
estimate of the time left (:mod:`station.service.estimate`); the command line prints them.

A function made of parts gives each part a share of its 0..1 (:func:`part`): the shares are the
parts' measured shares of the time on this machine's booth settings (each caller says where it
measured them), so that the fraction grows about evenly with time and an estimate made from its
pace holds.  :class:`Work` counts units of a known cost (iterations, frames) toward a total that
may change once the work knows better what is left (the fit learns after its starts how many of
them it refines), without the fraction ever going back.
"""

from __future__ import annotations

from collections.abc import Callable

Progress = Callable[[float, str], None]


def silent(fraction: float, message: str) -> None:
    """A progress callback that reports nowhere."""


def part(report: Progress | None, start: float, end: float) -> Progress:
    """The callback for one part of a computation: the part's own 0..1 becomes ``start..end`` of
    the whole (values outside 0..1 are clamped); ``report`` None gives :func:`silent`."""
    if report is None:
        return silent
    if not 0.0 <= start <= end <= 1.0:
        raise ValueError(f"a part spans 0 <= start <= end <= 1, got {start}..{end}")

    def sub(fraction: float, message: str) -> None:
        report(start + (end - start) * min(max(float(fraction), 0.0), 1.0), message)

    return sub


class Work:
    """Units of work (iterations, frames) done toward a total, reported as a fraction that only grows.

    :meth:`revise` sets a new total of units while some are done: the fraction reached stays, and
    what is left of 0..1 is spread over the units still to do.  So a total first planned too large
    (or too small) never makes the fraction go back; it only changes the pace from then on.
    """

    def __init__(self, report: Progress | None, total: float):
        if total <= 0:
            raise ValueError(f"the work needs a positive total of units, got {total}")
        self._report = report or silent
        self._total = float(total)
        self._done = 0.0
        self._base_fraction = 0.0  # the fraction and the units done at the last revision
        self._base_done = 0.0

    @property
    def fraction(self) -> float:
        left = self._total - self._base_done
        if left <= 0:
            return 1.0
        share = min(max((self._done - self._base_done) / left, 0.0), 1.0)
        return self._base_fraction + (1.0 - self._base_fraction) * share

    @property
    def done(self) -> float:
        return self._done

    @property
    def total(self) -> float:
        return self._total

    def advance(self, units: float, message: str) -> float:
        """Count ``units`` more done and report; returns the fraction reported."""
        self._done += max(float(units), 0.0)
        f = self.fraction
        self._report(f, message)
        return f

    def revise(self, total: float) -> None:
        """The work now needs ``total`` units in all (those done included); reports nothing."""
        self._base_fraction, self._base_done = self.fraction, self._done
        self._total = max(float(total), self._done)
