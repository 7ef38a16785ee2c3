"""The pool of base scenarios an editing episode starts from: loaded once, padded, on the device.

Every scenario is padded to the same N (``max_agents``), R (``max_regions``) and the pool's
largest L, P, S, so that any draw of rows is one batched :class:`~marl_edit.scenario.Scenario`
and edits, risk and rollouts run without re-padding. The lane geometry and the base scenarios'
anchor risk (``n_safe``) are computed once here: an editing episode never changes the lanes, and
the base of an episode is a pool row. The AV's anchors are computed once too (they depend only
on the AV at t_now and the lanes, which no edit touches): :attr:`Pool.anchors`, and so are the
steps at which they leave the road (:attr:`Pool.anchor_off_road`).

Sources (:class:`~marl_edit.env.config.PoolSpec`):

- ``highway`` / ``merge`` / ``intersection``: ``pool_size`` highway-env scenarios of
  :func:`marl_edit.sources.highway.generate` (seed ``pool_seed``, cached under
  ``<cache_dir>/scenarios``);
- ``commonroad:PATH``: AV-centric windows (:class:`~marl_edit.sources.dataset.Centric` AV) of a
  built dataset folder (loaded) or of CommonRoad XML files / a folder of them (built once into
  ``<cache_dir>/datasets/env-<key>``, the split taken from the paths); ``pool_size`` windows are
  drawn without replacement with a generator seeded by ``pool_seed`` (all if fewer).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path

import torch

from marl_edit.config import ConfigError
from marl_edit.env.config import EnvConfig, PoolKind, PoolSpec
from marl_edit.geometry import lanes as L
from marl_edit.risk import AnchorRisk, Anchors
from marl_edit.scenario import Scenario
from marl_edit.sources import dataset as D
from marl_edit.sources import highway

RISK_CHUNK = 256
"""Pool rows per call when the base scenarios' risk is computed (bounds memory)."""


@dataclasses.dataclass(frozen=True)
class Pool:
    """P padded base scenarios on one device."""

    spec: PoolSpec
    scenarios: Scenario
    """Shape: [P, N, T, ...] (N = max_agents, R = max_regions)."""
    geometry: L.LaneGeometry
    """Lane segments of ``scenarios`` ([P, L, Q])."""
    anchors: Anchors
    """The risk model's anchors of each base scenario ([P, M, H + 1, 4])."""
    n_safe: torch.Tensor
    """Safe anchors of each base scenario (:class:`~marl_edit.risk.AnchorRisk`). Shape: [P]."""
    anchor_off_road: torch.Tensor
    """Steps at which each anchor leaves the drivable area (:meth:`AnchorRisk.road_steps`):
    no edit changes them, so the risk of an edited scene takes them from here (``road_step``).
    Shape: [P, M, H] (bool)."""

    @property
    def size(self) -> int:
        return self.scenarios.batch_size

    def draw(self, generator: torch.Generator, k: int) -> torch.Tensor:
        """``k`` pool indices drawn uniformly with replacement (CPU generator). long [k] (CPU)."""
        return torch.randint(0, self.size, (k,), generator=generator)

    def rows(self, index: torch.Tensor) -> tuple[Scenario, L.LaneGeometry]:
        """The base scenarios and their geometry at pool indices ``index`` [k]."""
        idx = index.to(self.scenarios.device)
        return self.scenarios.index(idx), self.geometry.rows(idx)


def _cache_dir(cfg: EnvConfig) -> Path:
    return Path(cfg.cache_dir) if cfg.cache_dir is not None else highway.default_cache_dir()


def _highway_pool(cfg: EnvConfig, kind: PoolKind) -> Scenario:
    traffic = highway.TrafficConfig()  # the default: shares the generation cache
    if traffic.n_agents > cfg.max_agents:
        traffic = dataclasses.replace(traffic, n_agents=cfg.max_agents)
    return highway.generate(  # a cached pool is read back without importing highway-env
        kind.value,
        cfg.pool_size,
        cfg.pool_seed,
        config=traffic,
        dtype=torch.float32,
        cache_dir=_cache_dir(cfg) / "scenarios",
    )


def _real_pool(cfg: EnvConfig, spec: PoolSpec) -> Scenario:
    window = D.WindowConfig(centric=D.Centric.AV, max_agents=cfg.max_agents)
    first = Path(spec.paths[0]).expanduser()
    if len(spec.paths) == 1 and (first / "manifest.json").is_file():
        ds = D.load(first)
        if ds.manifest.get("window", {}).get("centric") != D.Centric.AV.value:
            raise ConfigError(f"EnvConfig.pool: {first} is not an AV-centric dataset")
    else:
        paths = sorted(str(Path(p).expanduser().resolve()) for p in spec.paths)
        splits = {D.split_of(p) for p in paths}
        if len(splits) != 1:
            raise ConfigError(f"EnvConfig.pool mixes train and held-out sources: {paths}")
        key = hashlib.sha256(
            json.dumps({"paths": paths, "window": dataclasses.asdict(window)}, default=str).encode()
        ).hexdigest()[:16]
        out = _cache_dir(cfg) / "datasets" / f"env-{key}"
        ds, _ = D.build(paths, out, split=splits.pop(), window=window)
    windows = ds.windows
    g = torch.Generator().manual_seed(cfg.pool_seed)
    pick = torch.randperm(len(ds), generator=g)[: cfg.pool_size].sort().values
    return windows.index(pick).to(dtype=torch.float32)


def load_pool(cfg: EnvConfig, risk: AnchorRisk | None = None) -> Pool:
    """Load (or generate / build) the pool of ``cfg``, pad it and move it to ``cfg.device``."""
    spec = cfg.pool_spec
    sc = _highway_pool(cfg, spec.kind) if spec.kind.is_highway_env else _real_pool(cfg, spec)
    if sc.num_agents > cfg.max_agents:
        raise ConfigError(
            f"EnvConfig.max_agents = {cfg.max_agents} < the pool's {sc.num_agents} agents"
        )
    if sc.region_box.shape[1] > cfg.max_regions:
        raise ConfigError(
            f"EnvConfig.max_regions = {cfg.max_regions} < the pool's {sc.region_box.shape[1]}"
        )
    sc = sc.pad(agents=cfg.max_agents, regions=cfg.max_regions).to(cfg.device).validate()
    geometry = L.LaneGeometry.from_scenario(sc)
    geometry.uniform  # noqa: B018 - computed once (one host sync); rows() keeps it
    risk = risk if risk is not None else AnchorRisk()
    parts = []
    for lo in range(0, sc.batch_size, RISK_CHUNK):
        chunk = sc.index(torch.arange(lo, min(lo + RISK_CHUNK, sc.batch_size)))
        anchors = risk.anchors(chunk)
        road = risk.road_steps(chunk, anchors)
        parts.append((anchors, risk(chunk, anchors, road_step=road).n_safe, road))
    first = parts[0][0]
    tl = None if first.target_lane is None else torch.cat([p[0].target_lane for p in parts])
    anchors = dataclasses.replace(
        first,
        state=torch.cat([p[0].state for p in parts]),
        exists=torch.cat([p[0].exists for p in parts]),
        target_lane=tl,
    )
    n_safe = torch.cat([p[1] for p in parts])
    return Pool(spec, sc, geometry, anchors, n_safe, torch.cat([p[2] for p in parts]))
