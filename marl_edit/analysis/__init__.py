"""Failure analysis: what kind of failure each collision is (:mod:`.modes`)."""

from marl_edit.analysis.modes import Mode, Modes, classify

__all__ = ["Mode", "Modes", "classify"]
