"""Realism and safety metrics: small pure torch functions returning a value and a validity mask,
registered by name in :mod:`marl_edit.metrics.registry`.

- :mod:`~marl_edit.metrics.kinematics`: speed / accel / jerk from positions, one SG smoothing step.
- :mod:`~marl_edit.metrics.histogram`: fixed-edge histograms, JSD, speed/accel/jerk realism.
- :mod:`~marl_edit.metrics.displacement`: ADE / FDE (L2 distance to a reference trajectory).
- :mod:`~marl_edit.metrics.collision_rate`: collision rate of a scenario set.
"""

from marl_edit.metrics import registry
from marl_edit.metrics.collision_rate import collision_rate, scenario_collided
from marl_edit.metrics.displacement import ade, fde, pointwise_l2
from marl_edit.metrics.histogram import (
    HistogramEdges,
    HistogramEdgesError,
    fit_edges,
    fit_kinematics_edges,
    histogram,
    histogram_counts,
    js_divergence,
    kinematics_histograms,
    kinematics_jsd,
)
from marl_edit.metrics.kinematics import (
    QUANTITIES,
    SG_POLYORDER,
    SG_WINDOW,
    Kinematics,
    savgol_kernel,
    smoothed_kinematics,
)
from marl_edit.metrics.registry import UnknownMetricError, get, names, register

__all__ = [
    "QUANTITIES",
    "SG_POLYORDER",
    "SG_WINDOW",
    "HistogramEdges",
    "HistogramEdgesError",
    "Kinematics",
    "UnknownMetricError",
    "ade",
    "collision_rate",
    "fde",
    "fit_edges",
    "fit_kinematics_edges",
    "get",
    "histogram",
    "histogram_counts",
    "js_divergence",
    "kinematics_histograms",
    "kinematics_jsd",
    "names",
    "pointwise_l2",
    "register",
    "registry",
    "savgol_kernel",
    "scenario_collided",
    "smoothed_kinematics",
]
