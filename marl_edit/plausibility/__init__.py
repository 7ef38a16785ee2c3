"""Generative plausibility models (CVAE, autoregressive), the K-bin reward normaliser and the
common-sense rules for added agents.

    from marl_edit.plausibility import load_default
    cvae = load_default("cvae")
    score = cvae.score(scenario, agent_index)     # [B], higher = less plausible
    reward = cvae.reward(scenario, agent_index)   # [B] in [0, 1]
    future = cvae.sample(scenario, agent_index, generator=g)  # [B, H, 4] (x, y, yaw, speed)

Model files are read by :mod:`~marl_edit.plausibility.loading`; test helpers (tiny untrained
models, synthetic traffic) live in :mod:`marl_edit.testing.plausibility`.
"""

from marl_edit.plausibility.autoregressive import ARConfig, ARModel
from marl_edit.plausibility.base import ModelKind, PlausibilityError, PlausibilityModel
from marl_edit.plausibility.cvae import CVAE, CVAEConfig
from marl_edit.plausibility.features import AgentFeatures, FeatureConfig, extract
from marl_edit.plausibility.loading import default_model_path, load_default, load_model
from marl_edit.plausibility.normalizer import NormalizerError, PiecewiseNormalizer
from marl_edit.plausibility.rules import CommonSenseConfig, RuleCheck, check_added_agent

__all__ = [
    "ARConfig",
    "ARModel",
    "AgentFeatures",
    "CVAE",
    "CVAEConfig",
    "CommonSenseConfig",
    "FeatureConfig",
    "ModelKind",
    "NormalizerError",
    "PiecewiseNormalizer",
    "PlausibilityError",
    "PlausibilityModel",
    "RuleCheck",
    "check_added_agent",
    "default_model_path",
    "extract",
    "load_default",
    "load_model",
]
