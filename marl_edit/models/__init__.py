"""Learned models of the editor: the VectorNet scene encoder and its forecasting pretraining.

- :mod:`~marl_edit.models.polylines`: the observation dict -> AV-centric polylines of vectors.
- :mod:`~marl_edit.models.vectornet`: ``VectorNet`` (subgraphs + global self-attention) ->
  scene embedding [B, D] and per-agent-slot embeddings [B, N, D].
- :mod:`~marl_edit.models.forecast`: the multi-modal trajectory head, its winner-takes-all
  loss, minADE / minFDE, the constant-velocity baseline, encoder files (``load_encoder``).

Layer: above ``sources`` (imports errors, files, config, geometry; never env, edits, jobs).
"""

from marl_edit.models.forecast import (
    ForecastConfig,
    Forecaster,
    ModelFileError,
    Targets,
    TrajectoryHead,
    constant_velocity,
    displacement,
    future_targets,
    load_encoder,
    min_ade_fde,
    save_encoder,
    wta_loss,
)
from marl_edit.models.polylines import (
    FEATURES,
    AgentWindow,
    PolylineConfig,
    Polylines,
    PolylineType,
    scene_polylines,
)
from marl_edit.models.vectornet import SceneEncoding, VectorNet, VectorNetConfig

__all__ = [
    "FEATURES",
    "AgentWindow",
    "ForecastConfig",
    "Forecaster",
    "ModelFileError",
    "PolylineConfig",
    "PolylineType",
    "Polylines",
    "SceneEncoding",
    "Targets",
    "TrajectoryHead",
    "VectorNet",
    "VectorNetConfig",
    "constant_velocity",
    "displacement",
    "future_targets",
    "load_encoder",
    "min_ade_fde",
    "save_encoder",
    "scene_polylines",
    "wta_loss",
]

# the hybrid-action actor / critic for rsl-rl (editor_policy, hybrid_distribution)
from marl_edit.models.editor_policy import (  # noqa: E402
    EDITOR_OBS_GROUPS,
    EDITOR_OBS_KEYS,
    EditorActor,
    EditorCritic,
    make_encoder,
)
from marl_edit.models.hybrid_distribution import (  # noqa: E402
    FALLBACK_SLOT,
    MASKED_LOGIT,
    HybridDistribution,
)

__all__ += [
    "EDITOR_OBS_GROUPS",
    "EDITOR_OBS_KEYS",
    "FALLBACK_SLOT",
    "MASKED_LOGIT",
    "EditorActor",
    "EditorCritic",
    "HybridDistribution",
    "make_encoder",
]
