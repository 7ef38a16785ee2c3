"""Risk model: anchor trajectories of the AV and the anchor risk score.

- :mod:`~marl_edit.risk.anchors`: the :class:`Anchors` batch;
- :mod:`~marl_edit.risk.grid`: grid anchors (lateral manoeuvre x constant acceleration);
- :mod:`~marl_edit.risk.kmeans`: k-means of real AV futures;
- :mod:`~marl_edit.risk.prototypes`: fitted prototype files and their placement in a scene;
- :mod:`~marl_edit.risk.model`: ``AnchorRisk`` (safe anchors, risk, solvable) and ``reward``.
"""

from marl_edit.risk.anchors import Anchors
from marl_edit.risk.grid import GridAnchorConfig, Lateral, grid_anchors, virtual_lane_scenario
from marl_edit.risk.kmeans import KMeansResult, ego_futures, kmeans
from marl_edit.risk.model import AnchorKind, AnchorRisk, RiskConfig, RiskResult, reward
from marl_edit.risk.prototypes import (
    PrototypeFileError,
    default_prototypes_path,
    fit_prototypes,
    load_prototypes,
    place_prototypes,
    save_prototypes,
)

__all__ = [
    "AnchorKind",
    "AnchorRisk",
    "Anchors",
    "GridAnchorConfig",
    "KMeansResult",
    "Lateral",
    "PrototypeFileError",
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
