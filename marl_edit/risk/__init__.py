"""Risk model: anchor trajectories of the AV (grid, k-means) and the anchor risk score."""

from marl_edit.risk.anchors import (
    Anchors,
    GridAnchorConfig,
    KMeansResult,
    Lateral,
    default_prototypes_path,
    ego_futures,
    fit_prototypes,
    grid_anchors,
    kmeans,
    load_prototypes,
    place_prototypes,
    save_prototypes,
    virtual_lane_scenario,
)
from marl_edit.risk.model import AnchorKind, AnchorRisk, RiskConfig, RiskResult, reward

__all__ = [
    "AnchorKind",
    "AnchorRisk",
    "Anchors",
    "GridAnchorConfig",
    "KMeansResult",
    "Lateral",
    "RiskConfig",
    "RiskResult",
    "default_prototypes_path",
    "ego_futures",
    "fit_prototypes",
    "grid_anchors",
    "kmeans",
    "load_prototypes",
    "place_prototypes",
    "save_prototypes",
    "reward",
    "virtual_lane_scenario",
]
