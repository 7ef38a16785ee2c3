"""Range checks for the fields of config dataclasses (run in their ``__post_init__``).

Each raises :class:`~marl_edit.config.loader.ConfigError` (a ``ValueError``, as a dataclass
``__post_init__`` should raise) naming the field and the value, e.g.
``WindowConfig.stride must be >= 1, got 0``.
"""

from __future__ import annotations

import math
import re

from marl_edit.config.loader import ConfigError

DEVICE_NAME = re.compile(r"cpu|cuda|cuda:\d+|mps")
"""torch device names a config accepts."""


def check_int(where: str, v, low: int, error: type[Exception] = ConfigError) -> None:
    """``v`` is an int (not a bool) and ``v >= low``; else raises ``error``."""
    if isinstance(v, bool) or not isinstance(v, int):
        raise error(f"{where} must be an int, got {v!r}")
    if v < low:
        raise error(f"{where} must be >= {low}, got {v!r}")


def check_number(
    where: str,
    v,
    *,
    low: float | None = None,
    strict: bool = True,
    error: type[Exception] = ConfigError,
) -> None:
    """``v`` is a finite real number (not a bool) and ``v > low`` (``>=`` if not ``strict``);
    else raises ``error``."""
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise error(f"{where} must be a finite number, got {v!r}")
    if low is not None and (v <= low if strict else v < low):
        raise error(f"{where} must be {'>' if strict else '>='} {low:g}, got {v!r}")


def check_in_range(
    where: str, v, lo: float, hi: float, *, lo_open: bool = False, hi_open: bool = False
) -> None:
    """``v`` is a finite number in ``[lo, hi]`` (``(`` / ``)`` where open)."""
    ok = isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
    ok = ok and (v > lo if lo_open else v >= lo) and (v < hi if hi_open else v <= hi)
    if not ok:
        interval = f"{'(' if lo_open else '['}{lo}, {hi}{')' if hi_open else ']'}"
        raise ConfigError(f"{where} must be in {interval}, got {v!r}")


def check_device_name(where: str, v) -> None:
    """``v`` is ``cpu``, ``cuda``, ``cuda:N`` or ``mps`` (whether it exists is checked by the job
    before it starts: :func:`marl_edit.jobs.checks.require_device`)."""
    if not isinstance(v, str) or not DEVICE_NAME.fullmatch(v):
        raise ConfigError(f"{where} must be 'cpu', 'cuda', 'cuda:N' or 'mps', got {v!r}")
