"""The prior-art search methods by name: each a module with a ``search(bases, geometry, planner,
*, budget, seed, traffic, edits, base_ids, config, ...) -> SearchResult``, its config class and
``search_edit_config(edits, config)`` (the EditConfig its logs replay with), run on one
:class:`~marl_edit.search.common.SearchProblem`. The editor (:mod:`marl_edit.search.editor`)
runs in its own env config beside them."""

from __future__ import annotations

import dataclasses
import importlib
from typing import TYPE_CHECKING

from marl_edit.config import ConfigError

if TYPE_CHECKING:  # the registry itself stays light: ``--help`` imports it
    from marl_edit.search.common import SearchProblem, SearchResult


@dataclasses.dataclass(frozen=True)
class Method:
    """One search method: where it lives and its config class."""

    name: str
    module: str
    config_class: str

    def load(self):
        """The method's module (imported on first use: botorch is heavy)."""
        return importlib.import_module(self.module)

    def default_config(self):
        """Its config with every default."""
        return getattr(self.load(), self.config_class)()

    def edit_config(self, edits, config):
        """The EditConfig the method's edit logs replay with."""
        return self.load().search_edit_config(edits, config)

    def search(self, problem: SearchProblem, config, **extra) -> SearchResult:
        """Run the method on ``problem`` with ``config`` (``extra``: the method's own inputs,
        such as STRIVE's ``il_model``)."""
        return self.load().search(
            problem.bases,
            problem.geometry,
            problem.planner,
            budget=problem.budget,
            seed=problem.seed,
            traffic=problem.traffic,
            edits=problem.edits,
            base_ids=problem.base_ids,
            config=config,
            **extra,
        )


METHODS: dict[str, Method] = {
    m.name: m
    for m in (
        Method("bo", "marl_edit.search.bo", "BOConfig"),
        Method("advsim", "marl_edit.search.advsim", "AdvSimConfig"),
        Method("strive", "marl_edit.search.strive", "StriveConfig"),
    )
}
"""The baselines: ``bo`` (Abeysirigoonawardena et al. 2019), ``advsim`` (Wang et al. 2021),
``strive`` (Rempe et al. 2022)."""


def method(name: str) -> Method:
    """The method called ``name``; a ConfigError naming the known ones otherwise."""
    if name not in METHODS:
        raise ConfigError(f"search method {name!r}: not one of {sorted(METHODS)}")
    return METHODS[name]
