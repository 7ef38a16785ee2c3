"""Evaluating planners and editors on edited scenes, as a library under the jobs:

- :mod:`~marl_edit.evaluation.stress`: :func:`stress_test` (planner and pool as objects or
  specs, no file I/O) -> :class:`StressResult`;
- :mod:`~marl_edit.evaluation.comparison`, :mod:`~.cells`, :mod:`~.fingerprints`,
  :mod:`~.tables`: every search method on the same bases, planners and budget (Table I), its
  resumable cells and tables;
- :mod:`~marl_edit.evaluation.measure`: what a drive shows (outcome rows, base drives, contact
  types, what was hit and by which edits, realism, a cell's measures);
- :mod:`~marl_edit.evaluation.editors`: an editor's statistics over episodes of the one episode
  runner (:mod:`marl_edit.search.episodes`);
- :mod:`~marl_edit.evaluation.stats`: :class:`Rate` (k of n with its Wilson interval) and
  :class:`DriveRates`.

The names below are imported on first use (PEP 562), so that a job's config (and with it
``marl-edit JOB --help``) does not load torch through this package.
"""

from __future__ import annotations

import typing

if typing.TYPE_CHECKING:
    from marl_edit.evaluation.stats import DriveRates, Rate
    from marl_edit.evaluation.stress import StressEpisode, StressResult, stress_test

__all__ = ["DriveRates", "Rate", "StressEpisode", "StressResult", "stress_test"]
_WHERE = {
    "DriveRates": "stats",
    "Rate": "stats",
    "StressEpisode": "stress",
    "StressResult": "stress",
    "stress_test": "stress",
}


def __getattr__(name: str):
    """The package's names, imported on first use."""
    if name in _WHERE:
        import importlib

        return getattr(importlib.import_module(f"marl_edit.evaluation.{_WHERE[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
