"""The windows the window-trained models learn from (``marl-edit pretrain forecast``,
``pretrain planner-il``) and their encoder batches.

Sources: the NGSIM train/ windows (the job finds or builds that dataset) with the NGSIM
heldout/ windows for evaluation (:func:`ngsim_windows`), or highway-env IDM/MOBIL traffic of a
training and an evaluation seed (:func:`highway_windows`); :func:`subset` then keeps a seeded
subset of the training windows and the first held-out ones.

Batches: :func:`observation` (a Scenario batch as the encoder's inputs), :func:`crop` (the slots
empty in the whole batch dropped), :func:`to_device`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Protocol

import torch

from marl_edit.models.polylines import SCENE_KEYS
from marl_edit.scenario import Scenario
from marl_edit.sources.dataset import Dataset

HIGHWAY_WORKERS_FROM = 16
"""highway-env scenario counts from which the traffic is recorded in two processes."""
OBS_KEYS = SCENE_KEYS
"""The observation keys (``EditorCore.observation``) the encoder reads, besides ``t_now``."""


class WindowChoice(Protocol):
    """The fields of a job config that :func:`highway_windows` and :func:`subset` read."""

    highway_n: int
    """highway-env scenarios to train on."""
    highway_seed: int
    """Seed of the highway-env training traffic."""
    highway_eval_n: int
    """highway-env scenarios to evaluate on."""
    highway_eval_seed: int
    """Seed of the highway-env evaluation traffic."""
    max_windows: int
    """Train on at most this many windows (a seeded subset; 0 = all)."""
    max_eval_windows: int
    """Evaluate on at most this many held-out windows (the first ones; 0 = all)."""
    seed: int
    """Seed of the subset."""


@dataclasses.dataclass(frozen=True)
class WindowSets:
    """Training and held-out windows, each with a line saying where it comes from."""

    train: Scenario
    heldout: Scenario
    description: str
    heldout_description: str


def ngsim_heldout(log: Callable[[str], None]) -> tuple[Scenario, str] | None:
    """(windows, description) of NGSIM heldout/, built (cached) if needed; None if absent."""
    from marl_edit.sources import commonroad, dataset
    from marl_edit.sources.highway import default_cache_dir

    path = default_cache_dir() / "datasets" / "ngsim-heldout"
    root = commonroad.default_data_dir()
    if root is not None and (root / "heldout").is_dir():
        ds, hit = dataset.build([root / "heldout"], path, split=dataset.Split.HELDOUT)
    elif (path / "manifest.json").is_file():
        ds = dataset.load(path, split=dataset.Split.HELDOUT)
    else:
        return None
    return ds.windows, f"NGSIM heldout dataset {path} ({ds.windows.batch_size} windows)"


def ngsim_windows(
    train: Dataset | None, path: Path, log: Callable[[str], None]
) -> WindowSets | None:
    """The NGSIM train windows (``train``: the dataset at ``path``, None if there is none) and
    the heldout/ ones (:func:`ngsim_heldout`); None when either is missing."""
    held = ngsim_heldout(log) if train is not None else None
    if train is None or held is None:
        return None
    desc = f"NGSIM train dataset {path} ({train.windows.batch_size} windows)"
    return WindowSets(train.windows, held[0], desc, held[1])


def highway_traffic(n: int, seed: int) -> Scenario:
    """``n`` highway-env highway scenarios of ``seed`` (cached in ``$MARL_EDIT_CACHE``)."""
    from marl_edit.sources.highway import default_cache_dir, generate

    # worker processes pay off only for many scenarios (same tensors either way)
    workers = 2 if n >= HIGHWAY_WORKERS_FROM else 1
    return generate(
        "highway", n, seed, cache_dir=default_cache_dir() / "scenarios", workers=workers
    )


def highway_windows(cfg: WindowChoice) -> WindowSets:
    """highway-env traffic: ``highway_n`` scenarios of ``highway_seed`` to train on,
    ``highway_eval_n`` of ``highway_eval_seed`` to evaluate on."""
    train = highway_traffic(cfg.highway_n, cfg.highway_seed)
    heldout = highway_traffic(cfg.highway_eval_n, cfg.highway_eval_seed)
    return WindowSets(
        train,
        heldout,
        f"highway-env highway traffic (n={cfg.highway_n}, seed={cfg.highway_seed})",
        f"highway-env highway traffic (n={cfg.highway_eval_n}, seed={cfg.highway_eval_seed})",
    )


def subset(sets: WindowSets, cfg: WindowChoice) -> WindowSets:
    """At most ``max_windows`` training windows (a subset drawn under ``seed``, in their order)
    and the first ``max_eval_windows`` held-out ones (0 = all)."""
    train, desc = sets.train, sets.description
    heldout, hdesc = sets.heldout, sets.heldout_description
    if cfg.max_windows and train.batch_size > cfg.max_windows:
        gen = torch.Generator().manual_seed(cfg.seed)
        keep = torch.randperm(train.batch_size, generator=gen)[: cfg.max_windows].sort().values
        train = train.index(keep)
        desc += f"; subset of {cfg.max_windows}"
    if cfg.max_eval_windows and heldout.batch_size > cfg.max_eval_windows:
        heldout = heldout.index(torch.arange(cfg.max_eval_windows))
        hdesc += f"; first {cfg.max_eval_windows}"
    return WindowSets(train, heldout, desc, hdesc)


# ----------------------------------------------------------------------------- batches
def observation(sc: Scenario) -> dict[str, torch.Tensor]:
    """The encoder's inputs of a Scenario batch (the keys of ``EditorCore.observation``)."""
    obs = {k: getattr(sc, k) for k in OBS_KEYS}
    obs["t_now"] = torch.full((sc.batch_size,), int(sc.t_now), dtype=torch.long)
    return obs


def crop(obs: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Drop the agent slots, lanes, lane points and regions empty in every row of the batch
    (the encoder is padding-invariant, so this only saves time). Agent slot 0 is kept."""
    out = dict(obs)
    a = obs["agent_valid"].any(-1).any(0)
    a[0] = True
    for k in ("agent_xy", "agent_yaw", "agent_speed", "agent_valid", "agent_size", "agent_type"):
        out[k] = out[k][:, a]
    lv = obs["lane_valid"]
    lanes = lv.any(-1).any(0)
    pts = lv.any(1).any(0).nonzero()
    p = int(pts.max()) + 1 if pts.numel() else 1
    out["lane_xy"] = obs["lane_xy"][:, lanes, :p]
    out["lane_valid"] = lv[:, lanes, :p]
    out["lane_width"] = obs["lane_width"][:, lanes]
    r = obs["region_valid"].any(0)
    out["region_box"] = obs["region_box"][:, r]
    out["region_valid"] = obs["region_valid"][:, r]
    return out


def to_device(obs: Mapping[str, torch.Tensor], device) -> dict[str, torch.Tensor]:
    """Every tensor of ``obs`` on ``device``."""
    return {k: v.to(device) for k, v in obs.items()}
