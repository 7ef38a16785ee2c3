"""Plausibility model files: read, check and rebuild a model; the shipped defaults.

The file format is described in :mod:`marl_edit.plausibility.base` (``MODEL_FORMAT``); this
module sits above :mod:`~marl_edit.plausibility.base` and both model modules, so that base
imports neither model.

    from marl_edit.plausibility.loading import load_default, load_model
    cvae = load_default("cvae")
"""

from __future__ import annotations

import os
from pathlib import Path

import torch

from marl_edit.files import check_header, load_torch
from marl_edit.plausibility.autoregressive import ARConfig, ARModel
from marl_edit.plausibility.base import (
    MODEL_FORMAT,
    MODEL_VERSION,
    ModelKind,
    PlausibilityError,
    PlausibilityModel,
)
from marl_edit.plausibility.cvae import CVAE, CVAEConfig
from marl_edit.plausibility.normalizer import NormalizerError, PiecewiseNormalizer

__all__ = [
    "ASSETS",
    "DEFAULT_FILES",
    "default_model_path",
    "load_default",
    "load_model",
    "model_classes",
    "model_from_payload",
    "read_payload",
]

ASSETS = Path(__file__).resolve().parents[1] / "assets"
DEFAULT_FILES = {ModelKind.CVAE: "plausibility_cvae.pt", ModelKind.AR: "plausibility_ar.pt"}


def model_classes() -> dict[ModelKind, tuple[type[PlausibilityModel], type]]:
    """kind -> (model class, config class)."""
    return {ModelKind.CVAE: (CVAE, CVAEConfig), ModelKind.AR: (ARModel, ARConfig)}


def read_payload(path: str | os.PathLike) -> dict:
    """``torch.load(weights_only=True)`` of a model file with its header checked; errors
    (:class:`~marl_edit.plausibility.base.PlausibilityError`) name the file and field."""
    payload = load_torch(path, "model", error=PlausibilityError)
    check_header(payload, MODEL_FORMAT, MODEL_VERSION, path, error=PlausibilityError)
    return payload


def model_from_payload(payload: dict, source: str) -> PlausibilityModel:
    """Rebuild a model from :meth:`PlausibilityModel.to_payload` data; errors name the field."""
    from marl_edit.config import ConfigError, build

    check_header(payload, MODEL_FORMAT, MODEL_VERSION, source, error=PlausibilityError)
    where = f"{source}: "
    try:
        kind = ModelKind(payload.get("kind"))
    except ValueError:
        known = ", ".join(repr(k.value) for k in ModelKind)
        raise PlausibilityError(
            f"{where}field 'kind' is {payload.get('kind')!r}; expected one of {known}"
        ) from None
    cls, cfg_cls = model_classes()[kind]
    cfg_data = payload.get("config")
    if not isinstance(cfg_data, dict):
        raise PlausibilityError(f"{where}field 'config' must be a mapping")
    try:
        cfg = build(cfg_cls, cfg_data, "config")
    except ConfigError as e:
        raise PlausibilityError(f"{where}{e}") from None
    state = payload.get("state_dict")
    if not isinstance(state, dict):
        raise PlausibilityError(f"{where}field 'state_dict' must be a mapping of tensors")
    with torch.device("meta"):  # the shapes without memory: a huge width allocates nothing
        expected = cls(cfg).state_dict()
    for name, ref in expected.items():
        if name not in state:
            raise PlausibilityError(f"{where}field 'state_dict.{name}' is missing")
        v = state[name]
        if not isinstance(v, torch.Tensor) or v.shape != ref.shape:
            got = tuple(v.shape) if isinstance(v, torch.Tensor) else type(v).__name__
            raise PlausibilityError(
                f"{where}field 'state_dict.{name}' has shape {got}, expected {tuple(ref.shape)}"
            )
        if not torch.isfinite(v).all():
            raise PlausibilityError(f"{where}field 'state_dict.{name}' holds non-finite values")
    extra = sorted(set(state) - set(expected))
    if extra:
        raise PlausibilityError(
            f"{where}field 'state_dict.{extra[0]}' is unknown to {cls.__name__}"
        )
    model = cls(cfg)
    model.load_state_dict(state)
    norm = payload.get("normalizer")
    if norm is not None:
        try:
            model.normalizer = PiecewiseNormalizer.from_dict(norm, source=f"{source} [normalizer]")
        except NormalizerError as e:
            raise PlausibilityError(str(e)) from None
    model.eval()
    return model


def load_model(path: str | os.PathLike) -> PlausibilityModel:
    """Load a model file written by :meth:`PlausibilityModel.save` (``weights_only=True``)."""
    return model_from_payload(read_payload(path), str(path))


def default_model_path(kind: ModelKind | str) -> Path:
    """Path of a shipped default model in ``marl_edit/assets``."""
    try:
        kind = ModelKind(kind)
    except ValueError:
        known = ", ".join(repr(k.value) for k in ModelKind)
        raise PlausibilityError(f"unknown model kind {kind!r}; expected one of {known}") from None
    return ASSETS / DEFAULT_FILES[kind]


def load_default(kind: ModelKind | str = ModelKind.CVAE) -> PlausibilityModel:
    """The shipped default model of ``kind`` ("cvae" or "ar"), trained on NGSIM train/."""
    return load_model(default_model_path(kind))
