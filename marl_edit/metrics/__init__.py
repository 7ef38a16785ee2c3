"""Realism and safety metrics: small pure torch functions returning a value and a validity mask,
registered by name in :mod:`marl_edit.metrics.registry`.

- :mod:`~marl_edit.metrics.histogram`: fixed-edge histograms, JSD, speed/accel/jerk realism.
- :mod:`~marl_edit.metrics.displacement`: ADE / FDE (L2 distance to a reference trajectory).
- :mod:`~marl_edit.metrics.il_distance`: L2 distance to the imitation planner's trajectory.
- :mod:`~marl_edit.metrics.collision_rate`: collision rate of a scenario set.
- :mod:`~marl_edit.metrics.rule_violations`: off-road, initial overlap, infeasibility, wrong way.
"""

from marl_edit.metrics import registry
from marl_edit.metrics.collision_rate import collision_rate, scenario_collided, wilson_interval
from marl_edit.metrics.displacement import ade, fde, pointwise_l2
from marl_edit.metrics.histogram import (
    HistogramEdges,
    HistogramEdgesError,
    fit_edges,
    fit_motion_edges,
    histogram,
    histogram_counts,
    js_divergence,
    motion_histograms,
    motion_jsd,
)
from marl_edit.metrics.il_distance import l2_to_reference
from marl_edit.metrics.registry import UnknownMetricError, get, names, register
from marl_edit.metrics.rule_violations import rule_violation_rate, rule_violations

__all__ = [
    "HistogramEdges",
    "HistogramEdgesError",
    "UnknownMetricError",
    "ade",
    "collision_rate",
    "wilson_interval",
    "fde",
    "fit_edges",
    "fit_motion_edges",
    "get",
    "histogram",
    "histogram_counts",
    "js_divergence",
    "l2_to_reference",
    "motion_histograms",
    "motion_jsd",
    "names",
    "pointwise_l2",
    "register",
    "registry",
    "rule_violation_rate",
    "rule_violations",
    "scenario_collided",
]
