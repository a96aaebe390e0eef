"""What a GRBL controller's settings mean for the platter on its X axis.

GRBL knows millimetres; the turntable reads X as degrees (see :mod:`.grbl`), so ``$100`` is steps
per degree, ``$110`` the top speed in degrees per minute, ``$120`` the acceleration in degrees per
second squared and ``$22`` whether there is a homing cycle. :class:`PlatterLimits` turns these into
what an operator plans with: the step size, the top speed, the time to reach it, the shortest turn,
and the settings a turn of a given length needs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from .grbl import SETTING_ACCELERATION, SETTING_HOMING_ENABLE, SETTING_MAX_RATE, SETTING_STEPS_PER_DEG
from .motion import cruise_needed, min_duration

#: The top step rate of GRBL on an 8-bit AVR (Arduino Uno); faster settings lose steps.
MAX_STEP_RATE_HZ = 30_000.0


@dataclass(frozen=True)
class PlatterLimits:
    """``steps_per_deg`` ($100), ``max_rate`` ($110, deg/min), ``accel`` ($120, deg/s^2),
    ``homing`` ($22)."""

    steps_per_deg: float
    max_rate: float
    accel: float
    homing: bool

    @classmethod
    def from_settings(cls, settings: dict[int, float]) -> "PlatterLimits":
        """From a ``$$`` dump ($N -> value); ``KeyError`` names a missing setting."""
        for number in (SETTING_STEPS_PER_DEG, SETTING_MAX_RATE, SETTING_ACCELERATION, SETTING_HOMING_ENABLE):
            if number not in settings:
                raise KeyError(f"the controller's settings lack ${number}")
        return cls(
            settings[SETTING_STEPS_PER_DEG],
            settings[SETTING_MAX_RATE],
            settings[SETTING_ACCELERATION],
            bool(settings[SETTING_HOMING_ENABLE]),
        )

    @property
    def top_speed(self) -> float:
        """deg/s."""
        return self.max_rate / 60.0

    @property
    def step_rate(self) -> float:
        """Steps per second at top speed (Hz)."""
        return self.steps_per_deg * self.top_speed

    def shortest(self, degrees: float = 360.0) -> float:
        """Shortest time (s) for a rest-to-rest turn of ``degrees``, ramps included."""
        return min_duration(abs(degrees), self.accel, self.top_speed)

    def rate_needed(self, degrees: float, seconds: float) -> float | None:
        """The least ``$110`` (deg/min) a turn of ``degrees`` in ``seconds`` needs at this
        acceleration; ``None`` when no rate will do (``$120`` too low)."""
        v = cruise_needed(degrees, seconds, self.accel)
        return None if v is None else v * 60.0

    def describe(self) -> list[str]:
        """One line per setting with what it means on the platter."""
        return [
            f"$100 = {self.steps_per_deg:g} steps/deg ({1.0 / self.steps_per_deg:.4g} deg per step)",
            f"$110 = {self.max_rate:g} deg/min (top speed {self.top_speed:.1f} deg/s, "
            f"{self.step_rate / 1000:.1f} kHz of steps)",
            f"$120 = {self.accel:g} deg/s^2 ({self.top_speed / self.accel:.2f} s to top speed)",
            f"$22  = {int(self.homing)} (homing {'on: locked at power-up until $H' if self.homing else 'off'})",
        ]

    def needs(self, degrees: float, seconds: float) -> tuple[float, float] | None:
        """The ``($120, $110)`` a turn of ``degrees`` in ``seconds`` needs, or ``None`` when these
        settings allow it: this acceleration and the least rate, or, when no rate helps at this
        acceleration, twice the least acceleration (which leaves a moderate cruise) and its rate."""
        if self.shortest(degrees) <= seconds:
            return None
        accel = self.accel
        rate = self.rate_needed(degrees, seconds)
        if rate is None:
            accel = float(math.ceil(8 * abs(degrees) / seconds**2))
            rate = cruise_needed(degrees, seconds, accel) * 60.0
        return accel, float(math.ceil(rate))

    def configure_options(self, degrees: float, seconds: float) -> str:
        """The options of ``station turntable configure`` that make the turn possible ("" when it
        already is)."""
        need = self.needs(degrees, seconds)
        if need is None:
            return ""
        accel, rate = need
        return (f"--acceleration {accel:g} " if accel != self.accel else "") + f"--max-rate {rate:g}"

    def verdict(self, degrees: float = 360.0, seconds: float = 30.0) -> str:
        """Whether a turn of ``degrees`` in ``seconds`` is possible, and if not what it needs."""
        text = f"shortest {degrees:g}-degree turn {self.shortest(degrees):.1f} s"
        need = self.needs(degrees, seconds)
        if need is None:
            return f"{text}: a {seconds:g} s turn is possible"
        accel, rate = need
        more = f"$120 >= {accel:g} deg/s^2 and " if accel != self.accel else ""
        return f"{text}: a {seconds:g} s turn needs {more}$110 >= {rate:g} deg/min"

    def warnings(self) -> list[str]:
        """What an operator should know before using these settings."""
        if self.step_rate > MAX_STEP_RATE_HZ:
            return [
                f"top speed needs {self.step_rate / 1000:.1f} kHz of steps; GRBL on an 8-bit "
                f"Arduino steps at most {MAX_STEP_RATE_HZ / 1000:.0f} kHz and will lose steps"
            ]
        return []
