"""Typed job configs and their YAML loader."""

from marl_edit.config.jobs import DataBuildConfig, DataSource, PlannerKind, SimulateConfig, World
from marl_edit.config.loader import ConfigError, build, load_config, to_dict

__all__ = [
    "DataBuildConfig",
    "DataSource",
    "ConfigError",
    "PlannerKind",
    "SimulateConfig",
    "World",
    "build",
    "load_config",
    "to_dict",
]
