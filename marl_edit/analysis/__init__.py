"""Failure analysis: each failure's mode (:mod:`marl_edit.sim.modes`, the rules on a drive, in the
simulator's layer so that the env can use them), adversary, necessary and minimal edits,
counterfactuals and clusters (:mod:`.failures`, :mod:`.clusters`, :mod:`.suite`)."""

from marl_edit.sim.modes import Mode, Modes, classify

__all__ = ["Mode", "Modes", "classify"]
