"""Scenario type, validation and on-disk format."""

from marl_edit.scenario.io import load, save
from marl_edit.scenario.scenario import DT, AgentType, Scenario, ScenarioError

__all__ = ["DT", "AgentType", "Scenario", "ScenarioError", "load", "save"]
