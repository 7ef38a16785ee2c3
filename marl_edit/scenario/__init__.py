"""Scenario type, validation and on-disk format."""

from marl_edit.scenario.io import load, save
from marl_edit.scenario.scenario import DT, AgentType, Scenario, ScenarioError, empty_map

__all__ = ["DT", "AgentType", "Scenario", "ScenarioError", "empty_map", "load", "save"]
