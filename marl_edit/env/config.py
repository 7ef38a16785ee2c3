"""Typed config of the batched editing environment: the scenario pool, padding, rewards.

    cfg = EnvConfig(pool="highway", num_envs=256)
    cfg = EnvConfig(pool="commonroad:/data/ngsim/train/a.xml,/data/ngsim/train/b.xml")

``pool`` stays a string (what a YAML file or a command line gives); :attr:`EnvConfig.pool_spec`
is its parsed, typed form (:class:`PoolSpec`), checked in ``__post_init__``.
"""

from __future__ import annotations

import dataclasses
import enum

from marl_edit.config import ConfigError
from marl_edit.config.fields import (
    MAX_BATCH,
    MAX_POOL,
    check_device_name,
    check_in_range,
    check_int,
    check_number,
)
from marl_edit.edits.apply import EditConfig
from marl_edit.plausibility import ModelKind
from marl_edit.sim.traffic import TrafficMode

MAX_EDITS_LIMIT = 255
"""Largest L_max: the edit index takes the low 8 bits of an edit seed (see ``core.edit_seed``)."""


class PoolKind(enum.Enum):
    """Where the pool's base scenarios come from."""

    HIGHWAY = "highway"
    """highway-env ``highway-v0`` traffic (:func:`marl_edit.sources.highway.generate`)."""
    MERGE = "merge"
    """highway-env ``merge-v0`` traffic."""
    INTERSECTION = "intersection"
    """highway-env ``intersection-v0`` traffic."""
    COMMONROAD = "commonroad"
    """Real AV-centric windows of CommonRoad recordings (NGSIM), or a dataset built from them."""

    @property
    def is_highway_env(self) -> bool:
        return self is not PoolKind.COMMONROAD


@dataclasses.dataclass(frozen=True)
class PoolSpec:
    """A parsed pool string: ``highway`` | ``merge`` | ``intersection`` | ``commonroad:PATH``.

    PATH is a built dataset folder (it holds ``manifest.json``), a folder of CommonRoad XML
    files, or one or more XML files separated by commas.
    """

    kind: PoolKind
    paths: tuple[str, ...] = ()
    """The real-data sources (``COMMONROAD`` only; empty for highway-env worlds)."""

    @staticmethod
    def parse(text: str) -> PoolSpec:
        if not isinstance(text, str):
            raise ConfigError(f"EnvConfig.pool must be a string, got {text!r}")
        head, sep, tail = text.partition(":")
        try:
            kind = PoolKind(head.strip())
        except ValueError:
            known = ", ".join(k.value for k in PoolKind if k.is_highway_env)
            raise ConfigError(
                f"EnvConfig.pool is {text!r}; expected one of {known} or 'commonroad:PATH'"
            ) from None
        if kind.is_highway_env:
            if sep:
                raise ConfigError(f"EnvConfig.pool {text!r}: a highway-env world takes no path")
            return PoolSpec(kind)
        paths = tuple(p.strip() for p in tail.split(",") if p.strip())
        if not paths:
            raise ConfigError(f"EnvConfig.pool {text!r}: 'commonroad:' needs a PATH")
        return PoolSpec(kind, paths)

    def __str__(self) -> str:
        return self.kind.value if not self.paths else f"{self.kind.value}:{','.join(self.paths)}"


@dataclasses.dataclass(frozen=True)
class RewardConfig:
    """Weights and switches of the editor's reward (see :mod:`marl_edit.env.core`).

    Per edit: ``w_plaus`` x plausibility + feasibility (``r_ok`` / ``-r_bad``) +
    ``w_commonsense`` x common-sense penalty; at the end: ``w_risk`` x risk reward +
    ``w_col`` x at-fault collision of the planner. gamma = 1 (no discount inside an episode).
    """

    w_plaus: float = 1.0
    """Weight of the normalised plausibility reward (in [0, 1]) of an edited / added agent."""
    r_ok: float = 0.1
    """Feasibility reward of an accepted edit (Terminate excluded)."""
    r_bad: float = 0.5
    """Feasibility penalty (subtracted) of a rejected edit."""
    w_commonsense: float = 0.5
    """Weight of the common-sense penalty of an added agent (-1 where a rule is violated)."""
    w_risk: float = 1.0
    """Weight of the anchor risk reward (:func:`marl_edit.risk.reward`, in [-1, 1])."""
    w_col: float = 1.0
    """Weight of the planner's at-fault collision (1 if it collided at fault) in the closed loop."""
    col_if_solvable: bool = True
    """The collision term counts only where some anchor stayed safe (n_safe > 0; without the
    risk model every scene counts): a crash the AV could not have avoided is not a failure the
    editor found, it is the penalised unsolvable case."""
    use_plausibility: bool = True
    use_risk: bool = True
    use_collision: bool = True
    """Run the closed-loop rollout of the planner at episode end (the costliest term)."""
    model: ModelKind = ModelKind.CVAE
    """Plausibility model (the shipped default of this kind), also Reconfigure's sampler."""
    novelty_decay: float = 1.0
    """Credit for new kinds of failure (:mod:`marl_edit.env.novelty`): the collision term of a
    failure whose cluster (mode, fault, party, where at t_now, AV speed band) was found n times
    before in this run is scaled by novelty_floor + (1 - novelty_floor) * novelty_decay ** n;
    1 = no decay (every failure counts)."""
    novelty_floor: float = 0.0
    """The share of the collision term that a failure of a cluster found before keeps however
    often it was found (with ``novelty_decay`` < 1), in [0, 1]."""

    def __post_init__(self):
        for f in ("w_plaus", "r_ok", "r_bad", "w_commonsense", "w_risk", "w_col"):
            check_number(f"RewardConfig.{f}", getattr(self, f), low=0.0, strict=False)
        check_in_range("RewardConfig.novelty_decay", self.novelty_decay, 0.0, 1.0, lo_open=True)
        check_in_range("RewardConfig.novelty_floor", self.novelty_floor, 0.0, 1.0)
        for f in ("use_plausibility", "use_risk", "use_collision", "col_if_solvable"):
            if not isinstance(getattr(self, f), bool):
                raise ConfigError(f"RewardConfig.{f} must be a bool, got {getattr(self, f)!r}")
        if not isinstance(self.model, ModelKind):
            raise ConfigError(f"RewardConfig.model must be a ModelKind, got {self.model!r}")


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """The batched editing core: B episodes over one padded pool of base scenarios."""

    pool: str = "highway"
    """Pool spec string (:class:`PoolSpec`); parsed form: :attr:`pool_spec`."""
    pool_size: int = 64
    """Base scenarios in the pool (highway-env: generated; real data: drawn from the windows,
    all of them if fewer)."""
    pool_seed: int = 0
    """Seed of the pool's generation / window draw (not of the episodes)."""
    seed: int = 0
    """Seed of the episodes' generator (base draws and per-episode seeds)."""
    num_envs: int = 16
    """B: episodes stepped at once."""
    max_agents: int = 32
    """N: agent slots per scenario (the pool is padded to it; free slots take added cars)."""
    max_regions: int = 4
    """R: undrivable-region slots per scenario."""
    max_edits: int = 6
    """L_max: edits per episode; the episode times out after this many without Terminate."""
    edits: EditConfig = EditConfig()
    reward: RewardConfig = RewardConfig()
    traffic: TrafficMode | None = None
    """Traffic of the final closed-loop rollout; None = REPLAY for highway-env pools (their logs
    are IDM traffic already), REPLAY_IDM for real data."""
    keep_solvable: bool = True
    """Refuse an edit that leaves the AV no safe anchor where the scene had one
    (``Reason.NO_SAFE_ANCHOR``; the risk model runs on every accepted edit): every scenario the
    editor makes keeps an escape, so every failure it finds is one the AV could have avoided.
    A base scenario that has no safe anchor already is edited as it is."""
    keep_logs: bool = True
    """Keep per-episode :class:`~marl_edit.edits.log.EditLog` (host-side bookkeeping)."""
    cache_dir: str | None = None
    """Where generated pools / built datasets are cached; None = ``sources.highway``'s
    ``default_cache_dir()`` (``$MARL_EDIT_CACHE`` or ``~/.cache/marl-edit``)."""
    device: str = "cpu"

    def __post_init__(self):
        PoolSpec.parse(self.pool)
        check_int("EnvConfig.pool_size", self.pool_size, 1, high=MAX_POOL)
        check_int("EnvConfig.pool_seed", self.pool_seed, 0)
        check_int("EnvConfig.seed", self.seed, 0)
        check_int("EnvConfig.num_envs", self.num_envs, 1, high=MAX_BATCH)
        check_int("EnvConfig.max_agents", self.max_agents, 2)
        check_int("EnvConfig.max_regions", self.max_regions, 1)
        check_int("EnvConfig.max_edits", self.max_edits, 1)
        if self.max_edits > MAX_EDITS_LIMIT:
            raise ConfigError(
                f"EnvConfig.max_edits must be <= {MAX_EDITS_LIMIT}, got {self.max_edits}"
            )
        if not isinstance(self.edits, EditConfig):
            raise ConfigError(f"EnvConfig.edits must be an EditConfig, got {self.edits!r}")
        if not isinstance(self.reward, RewardConfig):
            raise ConfigError(f"EnvConfig.reward must be a RewardConfig, got {self.reward!r}")
        if self.traffic is not None and not isinstance(self.traffic, TrafficMode):
            raise ConfigError(f"EnvConfig.traffic must be a TrafficMode, got {self.traffic!r}")
        for f in ("keep_solvable", "keep_logs"):
            if not isinstance(getattr(self, f), bool):
                raise ConfigError(f"EnvConfig.{f} must be a bool, got {getattr(self, f)!r}")
        if self.cache_dir is not None and not isinstance(self.cache_dir, str):
            raise ConfigError(f"EnvConfig.cache_dir must be a string, got {self.cache_dir!r}")
        check_device_name("EnvConfig.device", self.device)
        if self.edits.undrivable.reacting_traffic is None:  # resolved from the traffic mode
            reacts = self.traffic_mode is not TrafficMode.REPLAY
            und = dataclasses.replace(self.edits.undrivable, reacting_traffic=reacts)
            object.__setattr__(self, "edits", dataclasses.replace(self.edits, undrivable=und))

    @property
    def pool_spec(self) -> PoolSpec:
        return PoolSpec.parse(self.pool)

    @property
    def traffic_mode(self) -> TrafficMode:
        """The final rollout's traffic (the default resolved by pool kind)."""
        if self.traffic is not None:
            return self.traffic
        return TrafficMode.REPLAY if self.pool_spec.kind.is_highway_env else TrafficMode.REPLAY_IDM
