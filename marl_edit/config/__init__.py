"""The YAML loader for typed, frozen config dataclasses (the job configs live in ``jobs``).

Base layer: imports nothing from ``marl_edit`` but ``errors``.
"""

from marl_edit.config.loader import (
    ConfigError,
    UniqueKeyLoader,
    apply_overrides,
    build,
    check_key,
    load_config,
    load_yaml,
    parse_override,
    parse_yaml,
    to_dict,
)

__all__ = [
    "ConfigError",
    "UniqueKeyLoader",
    "apply_overrides",
    "build",
    "check_key",
    "load_config",
    "load_yaml",
    "parse_override",
    "parse_yaml",
    "to_dict",
]
