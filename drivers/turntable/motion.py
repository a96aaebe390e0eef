"""Trapezoidal speed profiles, as GRBL's planner runs one block that starts and ends at rest.

A block of ``distance`` degrees at a nominal (cruise) speed ``v`` with acceleration ``a`` ramps up
at ``a``, cruises at ``v`` and ramps down at ``a``:

    duration T = D / v + v / a            (when D >= v^2 / a, i.e. the cruise speed is reached)
    T = 2 * sqrt(D / a)                   (triangular profile otherwise, peak speed sqrt(a D))

The driver inverts this to pick the feed that makes a rotation last the requested time
(:func:`cruise_for_duration`); the simulated firmware integrates it to move its platter
(:class:`Trapezoid`). Units: degrees, seconds, degrees/second, degrees/second^2.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field


@dataclass(frozen=True)
class Trapezoid:
    """Speed profile over ``distance`` (deg, >= 0) from speed ``v0`` down to rest.

    ``cruise`` (deg/s) is the nominal speed, ``accel`` (deg/s^2) the acceleration. With ``v0 > 0``
    it also models a feed hold: ``Trapezoid(v0**2 / (2 a), cruise=v0, accel=a, v0=v0)`` is a pure
    deceleration. If the distance is too short to stop from ``v0`` at ``accel``, the deceleration
    is raised to fit (the profile never overshoots ``distance``).
    """

    distance: float
    cruise: float
    accel: float
    v0: float = 0.0
    peak: float = field(init=False)
    decel: float = field(init=False)
    t_accel: float = field(init=False)  # end of the ramp up, s
    t_cruise: float = field(init=False)  # end of the cruise, s
    duration: float = field(init=False)  # s
    d_accel: float = field(init=False)
    d_cruise: float = field(init=False)

    def __post_init__(self) -> None:
        d, v, a, v0 = self.distance, self.cruise, self.accel, self.v0
        if d < 0 or v <= 0 or a <= 0 or v0 < 0:
            raise ValueError(f"invalid profile: distance={d}, cruise={v}, accel={a}, v0={v0}")
        v = max(v, v0)
        decel = a
        if d == 0:
            peak = t_acc = d_acc = d_cr = t_cr = total = 0.0
        else:
            d_acc = (v * v - v0 * v0) / (2 * a)
            d_dec = v * v / (2 * a)
            if d_acc + d_dec <= d:
                peak = v
            else:
                # Never reaches cruise: the peak where ramp-up and ramp-down distances add up to d.
                peak = math.sqrt(a * d + v0 * v0 / 2)
                if peak < v0:  # cannot even stop in time at `a`: decelerate harder, from v0
                    peak, decel = v0, v0 * v0 / (2 * d)
                d_acc = (peak * peak - v0 * v0) / (2 * a)
                d_dec = peak * peak / (2 * decel)
            d_cr = max(0.0, d - d_acc - d_dec)
            t_acc = (peak - v0) / a
            t_cr = t_acc + d_cr / peak
            total = t_cr + peak / decel
        for name, value in (
            ("peak", peak),
            ("decel", decel),
            ("t_accel", t_acc),
            ("t_cruise", t_cr),
            ("duration", total),
            ("d_accel", d_acc),
            ("d_cruise", d_cr),
        ):
            object.__setattr__(self, name, value)

    def position(self, t: float) -> float:
        """Distance covered (deg) ``t`` seconds after the start, clamped to [0, distance]."""
        if t <= 0:
            return 0.0
        if t >= self.duration:
            return self.distance
        if t < self.t_accel:
            return self.v0 * t + 0.5 * self.accel * t * t
        if t < self.t_cruise:
            return self.d_accel + self.peak * (t - self.t_accel)
        u = t - self.t_cruise
        d = self.d_accel + self.d_cruise + self.peak * u - 0.5 * self.decel * u * u
        return min(d, self.distance)

    def velocity(self, t: float) -> float:
        """Speed (deg/s) ``t`` seconds after the start (0 outside the profile)."""
        if t < 0 or t >= self.duration:
            return 0.0
        if t < self.t_accel:
            return self.v0 + self.accel * t
        if t < self.t_cruise:
            return self.peak
        return max(0.0, self.peak - self.decel * (t - self.t_cruise))

    def time_at(self, distance: float) -> float:
        """Seconds after the start at which ``distance`` (deg, in [0, distance]) is covered."""
        d = min(max(distance, 0.0), self.distance)
        if d <= self.d_accel and self.accel > 0 and self.t_accel > 0:
            return (-self.v0 + math.sqrt(self.v0 * self.v0 + 2 * self.accel * d)) / self.accel
        if d <= self.d_accel + self.d_cruise:
            return self.t_accel + (d - self.d_accel) / self.peak if self.peak > 0 else 0.0
        u = d - self.d_accel - self.d_cruise
        disc = max(0.0, self.peak * self.peak - 2 * self.decel * u)
        return self.t_cruise + (self.peak - math.sqrt(disc)) / self.decel


def min_duration(distance: float, accel: float, max_rate: float) -> float:
    """Shortest time (s) to move ``distance`` deg from rest to rest at ``accel`` deg/s^2 and at
    most ``max_rate`` deg/s."""
    return Trapezoid(abs(distance), max_rate, accel).duration


def cruise_needed(distance: float, seconds: float, accel: float) -> float | None:
    """Cruise speed (deg/s) a rest-to-rest move of ``distance`` deg needs to last ``seconds`` at
    ``accel`` deg/s^2, with no max rate in the way; ``None`` when the acceleration is too low for
    any speed (``accel * seconds^2 < 4 * distance``: the triangular profile is already too slow)."""
    d = abs(distance)
    disc = accel * accel * seconds * seconds - 4 * accel * d
    if disc < 0:
        return None
    return (accel * seconds - math.sqrt(disc)) / 2


def cruise_for_duration(distance: float, seconds: float, accel: float, max_rate: float) -> float:
    """Cruise speed (deg/s) for which a rest-to-rest move of ``distance`` deg lasts ``seconds``.

    Solves ``T = D / v + v / a`` for the slower root ``v = (a T - sqrt(a^2 T^2 - 4 a D)) / 2``, so
    the ramps at ``accel`` deg/s^2 are part of the requested duration rather than added to it.
    Raises ``ValueError`` when the move cannot be made that fast with this acceleration and
    ``max_rate`` (deg/s), naming the shortest possible duration.
    """
    d = abs(distance)
    if d == 0:
        raise ValueError("distance must be non-zero")
    if seconds <= 0 or accel <= 0 or max_rate <= 0:
        raise ValueError(f"seconds, accel and max_rate must be positive ({seconds}, {accel}, {max_rate})")
    fastest = min_duration(d, accel, max_rate)
    if seconds < fastest:
        raise ValueError(
            f"{d:.3f} deg cannot be turned in {seconds:.3f} s: with acceleration {accel:.3f} deg/s^2 "
            f"and max rate {max_rate * 60:.1f} deg/min the shortest is {fastest:.3f} s"
        )
    disc = accel * accel * seconds * seconds - 4 * accel * d
    v = (accel * seconds - math.sqrt(max(disc, 0.0))) / 2
    return min(v, max_rate)
