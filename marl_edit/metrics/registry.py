"""Metrics registered by name, so configs and report tools can refer to them as strings.

    @register("ade")
    def ade(a, b, valid): ...

    get("ade")(a, b, valid)

Importing :mod:`marl_edit.metrics` (which any ``marl_edit.metrics.*`` import does) registers all
built-in metrics.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TypeVar

from marl_edit.errors import MarlEditError

F = TypeVar("F", bound=Callable)

_REGISTRY: dict[str, Callable] = {}


class UnknownMetricError(MarlEditError, KeyError):
    """No metric registered under that name; the message lists the known names."""

    def __str__(self) -> str:  # KeyError would repr() the message
        return str(self.args[0]) if self.args else ""


def register(name: str) -> Callable[[F], F]:
    """Decorator registering a metric callable under ``name`` (returns it unchanged).

    Registering a second, different callable under a taken name raises ValueError.
    """
    if not isinstance(name, str) or not name:
        raise ValueError(f"metric name must be a non-empty string, got {name!r}")

    def deco(fn: F) -> F:
        old = _REGISTRY.get(name)
        if (
            old is not None
            and old is not fn
            and (getattr(old, "__module__", None), getattr(old, "__qualname__", None))
            != (getattr(fn, "__module__", None), getattr(fn, "__qualname__", None))
        ):
            raise ValueError(
                f"metric {name!r} is already registered to {old.__module__}.{old.__qualname__}"
            )
        _REGISTRY[name] = fn
        return fn

    return deco


def get(name: str) -> Callable:
    """The metric registered under ``name``; :class:`UnknownMetricError` (a KeyError) if none."""
    try:
        return _REGISTRY[name]
    except KeyError:
        raise UnknownMetricError(
            f"unknown metric {name!r}; known metrics: {', '.join(names()) or '(none)'}"
        ) from None


def names() -> tuple[str, ...]:
    """Registered metric names, sorted."""
    return tuple(sorted(_REGISTRY))
