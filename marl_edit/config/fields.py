"""Range checks for the fields of config dataclasses (run in their ``__post_init__``).

Each raises :class:`~marl_edit.config.loader.ConfigError` (a ``ValueError``, as a dataclass
``__post_init__`` should raise) naming the field and the value, e.g.
``WindowConfig.stride must be >= 1, got 0``.
"""

from __future__ import annotations

import math
import re

from marl_edit.config.loader import ConfigError
from marl_edit.errors import short_repr

DEVICE_NAME = re.compile(r"cpu|cuda|cuda:\d+|mps")
"""torch device names a config accepts."""


INT64_MAX = 2**63 - 1
"""The largest int a config holds: seeds and sizes become 64-bit tensors and numpy draws."""
MAX_EPISODES = 10_000_000
"""Upper bound of an episode / scenario / drive count (a run of a week on a GPU is far below)."""
MAX_POOL = 1_000_000
"""Upper bound of a pool's or a set's base scenarios (each is padded tensors in memory)."""
MAX_BATCH = 65_536
"""Upper bound of the envs (rows) run at once."""


def check_int(
    where: str, v, low: int, error: type[Exception] = ConfigError, high: int = INT64_MAX
) -> None:
    """``v`` is an int (not a bool) and ``low <= v <= high`` (``high``: by default the 64-bit
    limit, as every config int ends up in a 64-bit tensor or numpy draw); else raises
    ``error``."""
    if isinstance(v, bool) or not isinstance(v, int):
        raise error(f"{where} must be an int, got {short_repr(v)}")
    if v < low:
        raise error(f"{where} must be >= {low}, got {short_repr(v)}")
    if v > high:
        raise error(f"{where} must be <= {high}, got {short_repr(v)}")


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
