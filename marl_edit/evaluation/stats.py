"""Rates and their intervals: one :class:`Rate` (k of n, its value and 95 % Wilson interval) for
every collision, at-fault and share figure a result reports, and :class:`DriveRates`, the
collision and at-fault rates of a set of closed-loop drives.
"""

from __future__ import annotations

import dataclasses

from marl_edit.metrics.collision_rate import wilson_interval

DIGITS = 6
"""Decimals of the rates and intervals written to reports."""


def _round(x: float | None, digits: int | None) -> float | None:
    return x if x is None or digits is None else round(x, digits)


@dataclasses.dataclass(frozen=True)
class Rate:
    """``k`` events of ``n`` trials: its value k / n and 95 % Wilson interval (None for n = 0,
    never NaN)."""

    k: int
    n: int

    def __post_init__(self):
        for name in ("k", "n"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int):
                raise TypeError(f"Rate.{name} must be an int, got {v!r}")
        if not 0 <= self.k <= self.n:
            raise ValueError(f"Rate: need 0 <= k <= n, got k = {self.k}, n = {self.n}")

    @property
    def value(self) -> float | None:
        """k / n; None for n = 0."""
        return None if self.n == 0 else self.k / self.n

    @property
    def ci95(self) -> tuple[float, float] | None:
        """The 95 % Wilson score interval (:func:`~marl_edit.metrics.wilson_interval`); None for
        n = 0."""
        return None if self.n == 0 else wilson_interval(self.k, self.n)

    def rounded(self, digits: int | None = DIGITS) -> float | None:
        """:attr:`value` rounded to ``digits`` (None: as is)."""
        return _round(self.value, digits)

    def ci95_rounded(self, digits: int | None = DIGITS) -> list[float] | None:
        """:attr:`ci95` as a list rounded to ``digits`` (None: as is)."""
        ci = self.ci95
        return None if ci is None else [_round(x, digits) for x in ci]

    def to_json(self, digits: int | None = None) -> dict:
        """``{"k", "n", "rate", "ci95"}`` (rounded to ``digits``; None: full precision)."""
        return {
            "k": self.k,
            "n": self.n,
            "rate": self.rounded(digits),
            "ci95": self.ci95_rounded(digits),
        }

    def __str__(self) -> str:
        if self.n == 0:
            return "n/a"
        lo, hi = self.ci95
        return f"{self.value:.3f} ({lo:.3f}-{hi:.3f})"


def share(k: int, n: int, digits: int | None = DIGITS) -> float | None:
    """k / n rounded (None for n = 0): a mean or share without an interval."""
    return None if n == 0 else _round(k / n, digits)


def median(xs: list[float]) -> float:
    """The median of a non-empty sorted list."""
    n = len(xs)
    return xs[n // 2] if n % 2 else (xs[n // 2 - 1] + xs[n // 2]) / 2


@dataclasses.dataclass(frozen=True)
class DriveRates:
    """The collision and at-fault rates of closed-loop drives, invalid drives (a plug-in
    planner failed) counted apart and left out of both; and how often the planner's actions
    were clipped (over every drive)."""

    drives: int
    collision: Rate
    at_fault: Rate
    clipped_actions: int = 0
    """Steps whose continuous action was outside the vehicle bounds (accel +-6 m/s^2, steer
    +-pi/3 rad) and was clipped (:func:`marl_edit.sim.bicycle.clip_action`), summed over the
    drives."""
    clipped_drives: int = 0
    """Drives with at least one clipped step."""

    @classmethod
    def of(cls, rows: list[dict]) -> DriveRates:
        """The rates of drive rows (dicts with ``collided``, ``at_fault``, ``invalid`` and
        ``clipped_actions``, as :func:`~marl_edit.evaluation.measure.drive_row` makes them)."""
        valid = [r for r in rows if not r["invalid"]]
        n = len(valid)
        col = sum(bool(r["collided"]) for r in valid)
        fault = sum(bool(r["at_fault"]) for r in valid)
        clipped = [int(r["clipped_actions"]) for r in rows]
        return cls(
            len(rows), Rate(col, n), Rate(fault, n), sum(clipped), sum(c > 0 for c in clipped)
        )

    @property
    def valid(self) -> int:
        return self.collision.n

    @property
    def invalid(self) -> int:
        return self.drives - self.valid

    def to_json(self) -> dict:
        """The report's shape: drives, valid, invalid, per rate its count, value and interval
        (``collisions``, ``collision_rate``, ``collision_ci95``, ``at_fault``, ...), and the
        clipped actions: their total, the drives with any, the mean per drive."""
        c, f = self.collision, self.at_fault
        return {
            "drives": self.drives,
            "valid": self.valid,
            "invalid": self.invalid,
            "collisions": c.k,
            "collision_rate": c.rounded(),
            "collision_ci95": c.ci95_rounded(),
            "at_fault": f.k,
            "at_fault_rate": f.rounded(),
            "at_fault_ci95": f.ci95_rounded(),
            "clipped_actions": self.clipped_actions,
            "clipped_drives": self.clipped_drives,
            "clipped_actions_mean": share(self.clipped_actions, self.drives),
        }
