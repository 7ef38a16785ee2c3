"""Risk model: anchor trajectories of the AV (grid, k-means) and the anchor risk score."""

from marl_edit.risk.anchors import (
    Anchors,
    GridAnchorConfig,
    KMeansResult,
    Lateral,
    ego_futures,
    grid_anchors,
    kmeans,
    place_prototypes,
    virtual_lane_scenario,
)
from marl_edit.risk.model import AnchorRisk, RiskConfig, RiskResult, reward

__all__ = [
    "AnchorRisk",
    "Anchors",
    "GridAnchorConfig",
    "KMeansResult",
    "Lateral",
    "RiskConfig",
    "RiskResult",
    "ego_futures",
    "grid_anchors",
    "kmeans",
    "place_prototypes",
    "reward",
    "virtual_lane_scenario",
]
