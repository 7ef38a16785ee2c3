"""``marl-edit eval``: every scenario-search method on the same bases, planners and budget, and
the paper's tables from those runs.

    marl-edit eval --config configs/eval_paper.yaml [--out DIR]

A *cell* is (scenario set, planner, method, seed). In a cell the method gets the set's ``n_bases``
base scenarios (a held-out pool: highway-env pools generated with ``pool_seed``, real data as
the windows drawn with it), the frozen planner and a budget of ``budget`` planner rollouts per
base scenario, and returns one final scenario per base: its most adversarial find
(:mod:`marl_edit.baselines.common`). Methods:

- ``editor``: the trained editor (``checkpoint``) samples ``budget`` editing episodes per base
  (one rollout each) and keeps the worst for the planner: an at-fault collision first, else the
  smallest gap to the AV. ``random``: uniform-random edits the same way, in the editor's own env
  config, so over the editor's own operation set (its ``edits.enabled``: the shipped editor's is
  Perturb / AddAgent / Reconfigure / Undrivable / Terminate). ``NAME=CHECKPOINT`` entries of
  ``ablation`` run like ``editor`` with their checkpoint, each in its own env config (M0-M3).
- ``editor-agents`` (a row only where ``agent_editor_checkpoint`` is given): an editor whose env
  config enables agent edits only (Perturb / AddAgent / Reconfigure, and Terminate; no
  Undrivable: M3 of the ablation is one), run like an ablation rung in its own env config.
  ``random-agents``: uniform-random edits with exactly that operation set, in that env config
  (without ``agent_editor_checkpoint``: the editor's env config with Undrivable switched off).
- ``bo``, ``advsim``, ``strive``: :mod:`marl_edit.baselines.bo`, :mod:`~marl_edit.baselines.advsim`,
  :mod:`~marl_edit.baselines.strive` with their default configs, except that STRIVE against the
  ``il`` planner optimises through that planner's own model (``StriveConfig.proxy = "il"``, the
  differentiable proxy) on ``strive_il_proxy_sets``; against ``ppo`` and ``idm``, which have no
  differentiable model here, and elsewhere, through the round's real drive (``proxy = "drive"``);
  and that AdvSim's population is ``min(AdvSimConfig.population, budget // 2)`` (at least 1), so
  that the budget buys at least two generations of its cross-entropy search
  (:func:`~marl_edit.baselines.advsim.population_for`; the default population 8 at budget 8 would
  be one generation: a single draw of random perturbations, never refitted). Each advsim cell
  records its ``population`` and ``generations``; ``table.md`` says when a cell had fewer than 2
  (a budget of 1).

The ordering checks compare like with like: the full editor against ``random`` (the same
operations), and ``editor-agents`` against ``random-agents``, BO, AdvSim and STRIVE (all of them
edit agents only; none places an Undrivable region).

Every rollout a method spends is counted where it happens (``rollouts`` in the cell), and the
table prints it. What is measured per cell, over its finals:

- the *feasibility filter* (the paper filters physically infeasible scenarios): a final in which
  some agent breaks the kinematic rule (:func:`~marl_edit.sim.rules.kinematic_infeasibility`)
  where its base did not is infeasible; it counts as no collision and is counted apart;
- collision rate and at-fault collision rate (counts ``*_n`` and per base ``*_per_base``, and a
  95 % Wilson interval over the cell's bases), the planner's drive of the final; invalid drives
  (a plug-in failed) count as none and are counted apart;
- what the failures hit: the finals holding an Undrivable region (``region_finals``: share of the
  finals with ``region_valid.any(-1)``; ``region_finals_n``), and the share of the at-fault
  failures (``at_fault_region``) and of all collisions (``collision_region``) whose first hit is
  a region (the drive's ``collided_with < 0``), with their counts (``*_region_n``);
- L2 [m], the plausibility of the edited agents (the paper's L2 to the imitation planner's
  trajectory): for each vehicle a method changed (its future or validity differs from the
  base's; added ones), the mean distance of its track over the IL model's 3 s horizon to the
  plan the shipped IL model makes for it from its past (:func:`edited_agents_l2`), averaged per
  final, then over the finals that changed a vehicle (``l2_il_rows``; the tables state this count,
  summed over a row's cells); ``l2_il_base`` is the same for every vehicle of the unedited bases
  (what logged traffic scores), ``l2_av_il`` the planner's drive against the IL plan for the AV
  (``metrics.l2_to_il``);
- speed / acceleration / jerk JSD [bits] of the finals' other vehicles against the bases' (real
  data for NGSIM sets; highway-env's IDM traffic for its pools), edges fitted on the bases;
- traffic-rule violations: the share of agents breaking at least one rule (``rule_violation_rate``
  ``any``);
- the budget curve: the share of bases with an at-fault collision found within r rollouts.

The tables: per (set, planner) block one row per method. Its at-fault and collision rates are
pooled over the seeds (every seed edits the same bases) with a 95 % Wilson interval *over the
bases*: each base's outcome averaged over the seeds, n = the block's bases (not bases x seeds:
the seeds of one base are not independent draws; the averaged outcomes lie in [0, 1], so this
interval is at least as wide as the binomial one of independent bases). The average over the
blocks pools every base of the row's blocks the same way (n = the bases of all of them). The
other columns are the mean ± sample sd over the seeds, and the average their mean over the
blocks; the region shares of the failures are pooled over the seeds (counts summed), then
averaged over the blocks.

A cell's ``fingerprint`` is the digest of everything its numbers depend on (``depends`` in the
cell): the cell format and metrics version, the package version and a sha256 of the package's
source (every ``marl_edit/**/*.py``, computed once per run) and of its other shipped data
(``marl_edit/assets`` but the planner and editor weights, which count per cell), the device, the
editor checkpoint's env config (every method's pools, traffic and edit rules), the IL model's
file (L2, STRIVE's il proxy), the set's data files (a real-data set), the planner (its
spec and weights: ``ppo`` / ``il`` their shipped files, a plug-in its ``file.py`` or module file),
and the method (an editor's checkpoint bytes and env config, ``random-agents``' env config, a
baseline's config values as this evaluation runs them). A cell of the folder whose fingerprint
differs is *stale*: it is rerun and replaced (``stale_cells`` in ``table.json`` names each and
what changed), never reused. A cell of another evaluation (``n_bases``, ``pool_seed`` or
``budget`` differ, or an older cell format) refuses the folder, nothing overwritten. A
config with more sets, planners or methods reuses the cells of one with fewer: a fingerprint is
of one cell's dependencies, not of the lists.

Output (``out``): ``cells/<set>__<planner>__<method>__s<seed>.json`` (one per cell, written
atomically: a killed evaluation resumes from the cells it finished),
``suites/<cell>/NNNN_<base id>/`` (each collision as ``edit_log.json``, ``final.scn.safetensors``
and ``scenario.json``, replayable by ``marl-edit replay``), ``table.json``, ``table.md``,
``ablation.md`` (with ``ablation``), ``bars.png``, ``histograms.png`` and ``budget.png``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import sys
import time
from pathlib import Path

from marl_edit.config import ConfigError, to_dict
from marl_edit.config.fields import check_int
from marl_edit.jobs import checks
from marl_edit.jobs.choices import check_planner
from marl_edit.record.policy import sanitise

METRICS_VERSION = 3
"""Bumped when what a cell measures changes (2: L2 of the edited agents; 3: the region hits,
counts and per-base outcomes, AdvSim's population), so old cells rerun."""
AGENT_EDITOR = "editor-agents"
"""The agent-only editor's row (``agent_editor_checkpoint``)."""
AGENT_RANDOM = "random-agents"
EDITOR_METHODS = ("editor", "random", AGENT_EDITOR, AGENT_RANDOM)
"""Methods that run :func:`editor_search` (the ablation rungs too)."""
RANDOM_METHODS = ("random", AGENT_RANDOM)
"""Uniform-random editors (no actor)."""
SEARCH_METHODS = {"bo": "BOConfig", "advsim": "AdvSimConfig", "strive": "StriveConfig"}
"""Search baselines: module of :mod:`marl_edit.baselines` -> its config class (defaults used)."""
METHODS = ("editor", "random", AGENT_RANDOM, *SEARCH_METHODS)
"""What ``methods`` may list (``editor-agents`` is given by ``agent_editor_checkpoint``)."""
AGENT_OPS = ("PERTURB", "ADD", "RECONFIGURE")
"""The agent edits (:class:`~marl_edit.edits.base.Op` names); with Terminate, all that an
agent-only editor may enable."""
LIKE_FOR_LIKE = {
    "editor": ("random",),
    AGENT_EDITOR: (AGENT_RANDOM, "bo", "advsim", "strive"),
}
"""The ordering checks: each editor against the methods of its own operation set."""
ADVSIM_GENERATIONS = 2
"""AdvSim's population is cut so that the budget buys at least this many generations."""
ROWS_PER_CHUNK = 256
"""Editor episodes stepped at once (bases x tries are cut into chunks of this many rows)."""
FORMAT = "marl-edit eval cell"
VERSION = 2


@dataclasses.dataclass(frozen=True)
class Config:
    """Evaluate scenario-search methods on the same bases, planners and rollout budget."""

    methods: tuple[str, ...] = METHODS
    """Methods to run (editor | random | random-agents | bo | advsim | strive)."""
    agent_editor_checkpoint: str | None = None
    """An editor restricted to agent edits (its env config enables Perturb / AddAgent /
    Reconfigure, no Undrivable; e.g. the ablation's M3), run as method ``editor-agents`` in its
    own env config, like an ablation rung; None: no such row."""
    ablation: tuple[str, ...] = ()
    """Ablation editors, ``NAME=CHECKPOINT`` each (M0=..., M1=...), run like ``editor``."""
    ablation_sets: tuple[str, ...] | None = None
    """The sets the ablation editors run on (a subset of ``sets``; None: every set);
    ``ablation.md`` averages over these alone, the editor's row too."""
    strive_il_proxy_sets: tuple[str, ...] | None = None
    """The sets on which STRIVE optimises through the ``il`` planner's own model when that
    planner is under test (None: every set); elsewhere, and against other planners, through the
    round's real drive. Each strive cell records its ``proxy``."""
    checkpoint: str = "default"
    """The editor (``default``: the shipped one); its env config (edit rules, pool padding,
    traffic) is every method's."""
    planners: tuple[str, ...] = ("ppo", "il")
    """Frozen planners under test (planner specs)."""
    sets: tuple[str, ...] = ("highway",)
    """Scenario sets: pool specs (highway | merge | intersection | commonroad:PATH), or
    ``ngsim-heldout``: every file of ``$MARL_EDIT_DATA/heldout`` (evaluation data only)."""
    n_bases: int = 32
    """Base scenarios per set."""
    pool_seed: int = 1000
    """Seed of the sets' pools (generation / window draws): not the editor's training pool (0)."""
    budget: int = 8
    """Planner rollouts per base scenario, for every method."""
    seeds: tuple[int, ...] = (0, 1, 2)
    """Seeds: each cell is run once per seed (mean and spread over them)."""
    out: str = "eval-out"
    """Output folder; a folder holding cells of another config is refused."""
    threads: int = 0
    """torch CPU threads per process (0: torch's default; with ``jobs`` > 1, the cores shared
    out)."""
    jobs: int = 1
    """Cells run at once, each in its own worker process (1: in this process). The cells are
    the same either way; their ``wall_s`` is measured in the process that ran them."""
    device: str = "cpu"
    quiet: bool = False

    def __post_init__(self):
        if not self.methods and not self.ablation and self.agent_editor_checkpoint is None:
            raise ConfigError("methods: give at least one method (or an ablation)")
        for m in self.methods:
            if m == AGENT_EDITOR:
                raise ConfigError(
                    f"methods: {AGENT_EDITOR!r} is the row of agent_editor_checkpoint (give "
                    "that field its checkpoint instead)"
                )
            if m not in METHODS:
                raise ConfigError(f"methods: unknown method {m!r}; expected one of {METHODS}")
        if len(set(self.methods)) != len(self.methods):
            raise ConfigError(f"methods: listed twice in {list(self.methods)}")
        ck = self.agent_editor_checkpoint
        if ck is not None:
            if not isinstance(ck, str) or not ck.strip():
                raise ConfigError(
                    f"agent_editor_checkpoint: expected a checkpoint path (or null), got {ck!r}"
                )
            # its file is checked when the run starts, as the ablation's (a config layer may
            # name a file a later override replaces)
        names = [a.partition("=")[0].strip() for a in self.ablation]
        for a, n in zip(self.ablation, names, strict=True):
            if "=" not in a or not n or not a.partition("=")[2].strip():
                raise ConfigError(f"ablation: expected NAME=CHECKPOINT, got {a!r}")
            if n in (*METHODS, AGENT_EDITOR) or not n.replace("_", "").replace("-", "").isalnum():
                raise ConfigError(f"ablation: name {n!r} must be a new word (not a method)")
        if len(set(names)) != len(names):
            raise ConfigError(f"ablation: a name is listed twice in {list(self.ablation)}")
        if not self.planners:
            raise ConfigError("planners: give at least one planner")
        for p in self.planners:
            check_planner("planners", p)
        if not self.sets:
            raise ConfigError("sets: give at least one scenario set")
        from marl_edit.env.config import PoolSpec

        for s in self.sets:
            PoolSpec.parse(resolve_set(s))
        for s in self.ablation_sets or ():
            if s not in self.sets:
                raise ConfigError(f"ablation_sets: {s!r} is not one of sets {list(self.sets)}")
        for s in self.strive_il_proxy_sets or ():
            if s not in self.sets:
                raise ConfigError(
                    f"strive_il_proxy_sets: {s!r} is not one of sets {list(self.sets)}"
                )
        if self.ablation_sets is not None and not self.ablation_sets:
            raise ConfigError("ablation_sets: give at least one set (or null: every set)")
        check_int("n_bases", self.n_bases, 1)
        check_int("pool_seed", self.pool_seed, 0)
        check_int("budget", self.budget, 1)
        if not self.seeds:
            raise ConfigError("seeds: give at least one seed")
        for s in self.seeds:
            check_int("seeds", s, 0)
        if len(set(self.seeds)) != len(self.seeds):
            raise ConfigError(f"seeds: a seed is listed twice in {list(self.seeds)}")
        check_int("threads", self.threads, 0)
        check_int("jobs", self.jobs, 1)
        if not str(self.out).strip():
            raise ConfigError("out: give a folder")

    @property
    def main_methods(self) -> tuple[str, ...]:
        """The rows of the main table: ``methods``, with ``editor-agents`` (where
        ``agent_editor_checkpoint`` is given) before ``random-agents`` (or last)."""
        if self.agent_editor_checkpoint is None:
            return self.methods
        m = list(self.methods)
        m.insert(m.index(AGENT_RANDOM) if AGENT_RANDOM in m else len(m), AGENT_EDITOR)
        return tuple(m)

    @property
    def all_methods(self) -> tuple[str, ...]:
        return self.main_methods + self.rungs

    @property
    def rungs(self) -> tuple[str, ...]:
        """The ablation editors' names, in order."""
        return tuple(a.partition("=")[0].strip() for a in self.ablation)

    def strive_proxy(self, set_spec: str, planner: str) -> str:
        """STRIVE's planner proxy in a cell (``strive_il_proxy_sets``)."""
        on = self.strive_il_proxy_sets is None or set_spec in self.strive_il_proxy_sets
        return "il" if planner == "il" and on else "drive"

    def methods_on(self, set_spec: str) -> tuple[str, ...]:
        """The methods that run on set ``set_spec``."""
        on = self.ablation_sets is None or set_spec in self.ablation_sets
        return self.all_methods if on else self.main_methods


NGSIM_HELDOUT = "ngsim-heldout"


def resolve_set(spec: str) -> str:
    """The pool spec of a set name (``ngsim-heldout``: the files of the data's ``heldout/``)."""
    if spec != NGSIM_HELDOUT:
        return spec
    from marl_edit.sources.commonroad import DATA_ENV_VAR, default_data_dir

    root = default_data_dir()
    held = root / "heldout" if root is not None else None
    files = sorted(held.glob("*.xml")) if held is not None and held.is_dir() else []
    if not files:
        raise ConfigError(
            f"sets: {NGSIM_HELDOUT} needs the NGSIM data: no heldout/*.xml under {root} "
            f"(set {DATA_ENV_VAR} to the commonroad-ngsim folder)"
        )
    return "commonroad:" + ",".join(str(f) for f in files)


# ----------------------------------------------------------------------------- the editor
def editor_search(env_cfg, pool, planner, actor, *, budget: int, seed: int):
    """The editor as a search method: ``budget`` sampled editing episodes per base of ``pool``
    (all of them: episode r of base b is row b * budget + r), one planner rollout each; per base
    the worst episode for the planner (an at-fault collision first, the earliest; else the
    smallest gap). ``actor`` None: uniform-random edits. Returns a
    :class:`~marl_edit.baselines.common.SearchResult`."""
    import torch

    from marl_edit.baselines.common import SearchResult, best_so_far, closest_gap
    from marl_edit.edits.action import NUM_PARAMS
    from marl_edit.env import EditorVecEnv
    from marl_edit.env.core import EPISODE_SEED_BITS
    from marl_edit.jobs.editor_eval import actor_editor, random_editor

    B, R = pool.size, budget
    n = B * R
    g = torch.Generator().manual_seed(seed)
    episode_seeds = torch.randint(0, 1 << EPISODE_SEED_BITS, (n,), generator=g)
    base_of = torch.arange(B).repeat_interleave(R)
    editor = random_editor(NUM_PARAMS) if actor is None else actor_editor(actor)
    finals, drives, logs = [None] * n, [None] * n, [None] * n
    gap = torch.full((n,), float("inf"), dtype=torch.float64)
    fault = torch.zeros(n, dtype=torch.bool)
    for lo in range(0, n, ROWS_PER_CHUNK):
        rows = torch.arange(lo, min(lo + ROWS_PER_CHUNK, n))
        cfg = dataclasses.replace(env_cfg, num_envs=rows.numel(), seed=seed, keep_logs=True)
        env = EditorVecEnv(cfg, planner, pool=pool)
        env.core.reset(base_index=base_of[rows], episode_seed=episode_seeds[rows])
        obs = env.get_observations()
        done = torch.zeros(rows.numel(), dtype=torch.bool)
        while not done.all():
            act = editor(obs, g).clone()
            act[done.to(act.device), 0] = -1.0  # a finished row idles (refused edits)
            obs, *_ = env.step(act)
            res = env.last_result
            if not res.finished.numel():
                continue
            gaps = closest_gap(res.final_rollout, res.final_scenario)
            for k, b in enumerate(res.finished.tolist()):
                i = int(rows[b])
                finals[i] = res.final_scenario.index([k])
                drives[i] = (res.final_rollout, k)
                logs[i] = res.finished_logs[b]
                gap[i] = gaps[k]
                fault[i] = bool(res.collided_at_fault[b])
                done[b] = True
    fault2, gap2 = fault.view(B, R), gap.view(B, R)
    # worst try per base: the first at-fault collision, else the smallest gap
    first_fault = torch.where(fault2.any(1), fault2.to(torch.long).argmax(1), -1)
    pick = torch.where(first_fault >= 0, first_fault, gap2.argmin(1))
    chosen = (torch.arange(B) * R + pick).tolist()
    from marl_edit.scenario import Scenario

    return SearchResult(
        final=Scenario.stack([finals[i] for i in chosen]),
        logs=[logs[i] for i in chosen],
        drive=_gather_rollouts([drives[i] for i in chosen]),
        rollouts=torch.full((B,), R, dtype=torch.long),
        objective=gap2[torch.arange(B), pick],
        best_so_far=best_so_far(fault2),
    )


def _gather_rollouts(parts):
    """One Rollout of rows ``(rollout, k)`` taken from several rollouts of the same horizon."""
    import torch

    from marl_edit.sim.rollout import Rollout

    fields = {}
    for f in dataclasses.fields(Rollout):
        fields[f.name] = torch.stack([getattr(r, f.name)[k] for r, k in parts])
    return Rollout(**fields)


# ----------------------------------------------------------------------------- one cell
class _Context:
    """What the cells share: the editor's env config, its actor, pools, planners, IL model."""

    def __init__(self, cfg: Config):
        from marl_edit.config import build
        from marl_edit.env import EnvConfig
        from marl_edit.jobs import editor_weights
        from marl_edit.jobs.generate import checkpoint_path

        self.cfg = cfg
        self.editors: dict[str, Path] = {"editor": checkpoint_path(cfg.checkpoint)}
        fields = {"editor": "checkpoint"}
        for a in cfg.ablation:
            name, _, ck = a.partition("=")
            self.editors[name.strip()] = checkpoint_path(ck.strip())
            fields[name.strip()] = f"ablation {name.strip()}"
        if cfg.agent_editor_checkpoint is not None:
            self.editors[AGENT_EDITOR] = checkpoint_path(cfg.agent_editor_checkpoint.strip())
            fields[AGENT_EDITOR] = "agent_editor_checkpoint"
        for name, path in self.editors.items():
            if not path.is_file():
                raise ConfigError(f"{fields[name]}: no such checkpoint {path}")
        self.env_cfgs = {}  # each editor's own env config (its operations, rules, reward)
        for name, path in self.editors.items():
            try:
                ck = editor_weights.load(path)
            except editor_weights.EditorCheckpointError as e:  # names the file and its field
                raise ConfigError(f"{fields[name]}: {e}") from None
            self.env_cfgs[name] = build(EnvConfig, ck["env"], f"{path}: env")
        self.env_cfg = self.env_cfgs["editor"]
        for name, ec in self.env_cfgs.items():
            for f in ("max_agents", "max_regions"):  # the shared pools' padding
                if getattr(ec, f) != getattr(self.env_cfg, f):
                    raise ConfigError(
                        f"{fields[name]}: its env {f} = {getattr(ec, f)} differs from the "
                        f"editor's {getattr(self.env_cfg, f)}; the methods must share the bases"
                    )
        if AGENT_EDITOR in self.env_cfgs:
            extra = set(op_names(self.env_cfgs[AGENT_EDITOR])) - {*AGENT_OPS, "TERMINATE"}
            if extra or not set(op_names(self.env_cfgs[AGENT_EDITOR])) & set(AGENT_OPS):
                raise ConfigError(
                    f"agent_editor_checkpoint: {self.editors[AGENT_EDITOR]} enables "
                    f"{op_names(self.env_cfgs[AGENT_EDITOR])} in its env config; an agent-only "
                    f"editor enables some of {list(AGENT_OPS)} (and TERMINATE) only"
                )
        # random-agents: editor-agents' env config (its operation set exactly), else the
        # editor's with Undrivable switched off
        if AGENT_EDITOR in self.env_cfgs:
            self.env_cfgs[AGENT_RANDOM] = self.env_cfgs[AGENT_EDITOR]
        else:
            e = self.env_cfg
            keep = tuple(o for o in e.edits.enabled if o.name in AGENT_OPS)
            self.env_cfgs[AGENT_RANDOM] = dataclasses.replace(
                e, edits=dataclasses.replace(e.edits, enabled=keep)
            )
        if AGENT_RANDOM in cfg.methods and not set(op_names(self.env_cfgs[AGENT_RANDOM])) & set(
            AGENT_OPS
        ):
            raise ConfigError(
                f"methods: {AGENT_RANDOM} needs an agent edit, but the editor's env config "
                f"enables {op_names(self.env_cfg)}"
            )
        self._pools: dict = {}
        self._planners: dict = {}
        self._actors: dict = {}
        self._il = None

    def pool(self, spec: str):
        from marl_edit.env import load_pool

        if spec not in self._pools:
            ec = self.set_config(spec)
            self._pools[spec] = (ec, load_pool(ec))
        return self._pools[spec]

    def set_config(self, spec: str, method: str = "editor"):
        """The env config of ``method`` (an editor's own, else the editor's) on set ``spec``."""
        return dataclasses.replace(
            self.env_cfgs.get(method, self.env_cfg),
            pool=resolve_set(spec),
            pool_size=self.cfg.n_bases,
            pool_seed=self.cfg.pool_seed,
            device=self.cfg.device,
        )

    def planner(self, spec: str):
        from marl_edit.planners import load

        if spec not in self._planners:
            self._planners[spec] = load(spec, self.cfg.device)
        return self._planners[spec]

    def actor(self, method: str, env_cfg, pool):
        """The editor actor of ``method`` (None for ``random`` and ``random-agents``)."""
        if method in RANDOM_METHODS:
            return None
        if method not in self._actors:
            from marl_edit.env import EditorVecEnv
            from marl_edit.jobs import editor_weights

            probe = EditorVecEnv(
                dataclasses.replace(env_cfg, num_envs=1), self.planner("idm"), pool=pool
            )
            path = self.editors[method]
            self._actors[method] = editor_weights.load_actor(
                path, probe.get_observations(), self.cfg.device
            )[0]
        return self._actors[method]

    def il_model(self):
        if self._il is None:
            from marl_edit.planners.imitation import default

            self._il = default(device=self.cfg.device).model
        return self._il


def op_names(env_cfg) -> list[str]:
    """The operations an env config enables (:class:`~marl_edit.edits.base.Op` names)."""
    return [o.name for o in env_cfg.edits.enabled]


def baseline_config(cfg: Config, set_spec: str, planner_spec: str, method: str):
    """(module, config) of search baseline ``method`` in a cell: its defaults, STRIVE's proxy
    (:meth:`Config.strive_proxy`), AdvSim's population cut to the budget
    (:data:`ADVSIM_GENERATIONS`)."""
    import importlib

    mod = importlib.import_module(f"marl_edit.baselines.{method}")
    config = getattr(mod, SEARCH_METHODS[method])()
    if method == "strive" and cfg.strive_proxy(set_spec, planner_spec) == "il":
        config = dataclasses.replace(config, proxy="il")  # the planner is differentiable
    if method == "advsim":
        pop = mod.population_for(cfg.budget, config.population, ADVSIM_GENERATIONS)
        config = dataclasses.replace(config, population=pop)
    return mod, config


def _search(ctx: _Context, set_spec: str, planner_spec: str, method: str, seed: int):
    """(SearchResult, the EditConfig its logs replay with, bases, pool) of one cell."""
    import torch

    env_cfg, pool = ctx.pool(set_spec)
    planner = ctx.planner(planner_spec)
    if method in SEARCH_METHODS:
        mod, config = baseline_config(ctx.cfg, set_spec, planner_spec, method)
        bases, geom = pool.rows(torch.arange(pool.size))
        ids = [_base_id(pool, i) for i in range(pool.size)]
        extra = {}
        if method == "strive" and config.proxy == "il":
            extra["il_model"] = ctx.il_model()
        res = mod.search(
            bases,
            geom,
            planner,
            budget=ctx.cfg.budget,
            seed=seed,
            traffic=env_cfg.traffic_mode,
            edits=env_cfg.edits,
            base_ids=ids,
            config=config,
            **extra,
        )
        return res, mod.search_edit_config(env_cfg.edits, config), env_cfg, pool
    env_cfg = ctx.set_config(set_spec, method)
    actor = ctx.actor(method, env_cfg, pool)
    res = editor_search(env_cfg, pool, planner, actor, budget=ctx.cfg.budget, seed=seed)
    return res, env_cfg.edits, env_cfg, pool


def _base_id(pool, i: int) -> str:
    ids = pool.scenarios.scenario_id
    return ids[i] if ids else f"{pool.spec}#{i}"


def _nanmean(x) -> float | None:
    import torch

    x = x[torch.isfinite(x)]
    return float(x.mean()) if x.numel() else None


def edited_agents_l2(il_model, bases, final, every_vehicle: bool = False):
    """Per row, the mean over its edited vehicles (a future or a validity that differs from
    the base's; added ones) of their L2 to the IL model's plan for them
    (:func:`~marl_edit.planners.imitation.agent_l2_to_il`); NaN for a row with none.
    ``every_vehicle``: every vehicle valid at now but the AV (the bases' own traffic). [B]."""
    import torch

    from marl_edit.planners.imitation import agent_l2_to_il
    from marl_edit.scenario import AgentType

    t0 = int(final.t_now)
    B = final.batch_size
    vf = final.agent_valid
    if every_vehicle:
        pick = vf[:, :, t0].clone()
    else:
        vb = bases.agent_valid.to(vf.device)
        moved = (final.agent_xy - bases.agent_xy.to(final.agent_xy)).norm(dim=-1) > 1e-3
        pick = ((vb != vf) | (moved & vf))[:, :, t0 + 1 :].any(-1) & vf[:, :, t0]
    pick &= AgentType.vehicle_mask(final.agent_type)
    pick[:, 0] = False
    rows, agents = pick.nonzero(as_tuple=True)
    out = torch.full((B,), math.nan, dtype=torch.float64)
    if rows.numel() == 0:
        return out
    per = agent_l2_to_il(il_model, final.index(rows), agents)
    fin = torch.isfinite(per)
    rows = rows.cpu()[fin]
    s = torch.zeros(B, dtype=torch.float64).index_add_(0, rows, per[fin])
    n = torch.zeros(B, dtype=torch.float64).index_add_(0, rows, torch.ones_like(per[fin]))
    return torch.where(n > 0, s / n.clamp(min=1), out)


def measure(bases, res, il_model, undrivable=None) -> dict:
    """The cell's numbers (module docstring) from its bases and a SearchResult."""

    import torch

    from marl_edit.jobs.stress import ci95, realism, vehicle_tracks
    from marl_edit.metrics import fit_motion_edges, l2_to_reference, motion_histograms
    from marl_edit.planners.imitation import reference_trajectory
    from marl_edit.sim import rules

    final, drive = res.final, res.drive
    B = final.batch_size
    infeasible = (
        rules.kinematic_infeasibility(final).any & ~rules.kinematic_infeasibility(bases).any
    ).any(-1)
    invalid = drive.invalid.cpu()
    infeasible = infeasible.cpu()
    keep = ~invalid & ~infeasible
    collided = drive.collided.cpu() & keep
    at_fault = drive.collided_at_fault.cpu() & keep
    ref, ok = reference_trajectory(il_model, final)
    H = min(ref.shape[1], drive.ego.shape[1] - 1)
    l2, l2_ok = l2_to_reference(drive.ego[:, 1 : H + 1, :2].to(ref), ref[:, :H], ok[:, :H])
    l2_ok = l2_ok.cpu() & ~invalid
    l2_edit = edited_agents_l2(il_model, bases, final)  # [B], NaN where nothing was edited
    l2_base = edited_agents_l2(il_model, bases, bases, every_vehicle=True)
    real = realism(bases, final, undrivable)  # the region rules: the env's Undrivable gates
    hist = None
    try:
        bxy, bvalid = vehicle_tracks(bases)
        edges = fit_motion_edges(bxy, bvalid, bases.dt, fitted_on="eval base scenarios")
        fxy, fvalid = vehicle_tracks(final)
        hb = motion_histograms(bxy, bvalid, bases.dt, edges)
        hf = motion_histograms(fxy, fvalid, bases.dt, edges)
        hist = {
            q: {"edges": edges.edges[q].tolist(), "base": hb[q].tolist(), "final": hf[q].tolist()}
            for q in hf
        }
    except ValueError:  # too few valid samples (tiny pools)
        pass
    n_col, n_fault = int(collided.sum()), int(at_fault.sum())
    region_final = final.region_valid.any(-1).cpu()
    hit_region = drive.collided_with.cpu() < 0  # the first hit is region -(1 + r)
    n_region = int(region_final.sum())
    n_fault_region = int((at_fault & hit_region).sum())
    n_col_region = int((collided & hit_region).sum())
    viol = (real.get("rule_violations") or {}).get("stressed") or {}
    return {
        "bases": B,
        "collision": n_col / B,
        "collision_n": n_col,
        "collision_ci": ci95(n_col, B),
        "collision_per_base": collided.int().tolist(),
        "at_fault": n_fault / B,
        "at_fault_n": n_fault,
        "at_fault_ci": ci95(n_fault, B),
        "at_fault_per_base": at_fault.int().tolist(),
        "region_finals": n_region / B,
        "region_finals_n": n_region,
        "at_fault_region": n_fault_region / n_fault if n_fault else None,
        "at_fault_region_n": n_fault_region,
        "collision_region": n_col_region / n_col if n_col else None,
        "collision_region_n": n_col_region,
        "infeasible": int(infeasible.sum()),
        "invalid": int(invalid.sum()),
        "l2_il": _nanmean(l2_edit[keep]),
        "l2_il_rows": int(torch.isfinite(l2_edit[keep]).sum()),
        "l2_il_base": _nanmean(l2_base),
        "l2_av_il": float(l2.double()[l2_ok].mean()) if l2_ok.any() else None,
        "jsd": real.get("jsd"),
        "violations": viol.get("any"),
        "rollouts": int(res.rollouts.sum()),
        "budget_curve": res.best_so_far.cpu().double().mean(0).tolist(),
        "histograms": hist,
    }


# ----------------------------------------------------------------------------- the job
def _digest(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True).encode()).hexdigest()[:16]


def _sha256_files(files, root: Path | None = None) -> str:
    """sha256 over ``files`` in order: each one's name (relative to ``root``) and bytes."""
    h = hashlib.sha256()
    for f in files:
        name = f.relative_to(root).as_posix() if root is not None else f.name
        h.update(name.encode() + b"\0")
        h.update(f.read_bytes())
        h.update(b"\0")
    return h.hexdigest()


def source_digest() -> str:
    """sha256 over the package's source: every ``marl_edit/**/*.py``, sorted, name and bytes."""
    root = Path(__file__).resolve().parents[1]
    return _sha256_files(sorted(root.rglob("*.py")), root)


def _package_data_digest(per_cell: set[Path]) -> str:
    """sha256 over the package's shipped data (``marl_edit/assets``) but ``per_cell``, the
    weights that count per cell (the planners', the shipped editor's)."""
    root = Path(__file__).resolve().parents[1] / "assets"
    files = sorted(f for f in root.rglob("*") if f.is_file() and f.resolve() not in per_cell)
    return _sha256_files(files, root)


class _Files:
    """sha256 of files' bytes, each read once per run."""

    def __init__(self):
        self._seen: dict[Path, str | None] = {}

    def __call__(self, path: Path | None) -> str | None:
        if path is None:
            return None
        path = Path(path).expanduser().resolve()
        if path not in self._seen:
            self._seen[path] = (
                hashlib.sha256(path.read_bytes()).hexdigest() if path.is_file() else None
            )
        return self._seen[path]


def _planner_file(spec: str) -> Path | None:
    """The file a planner spec's behaviour comes from beyond the package's source: the shipped
    weights of ``ppo`` / ``il``, a plug-in's ``file.py`` or its module's file; None for the
    built-ins without weights (``idm``, ``log``: the source digest covers them)."""
    if spec == "ppo":
        from marl_edit.planners.ppo import SHIPPED

        return SHIPPED
    if spec == "il":
        from marl_edit.planners.imitation import SHIPPED_WEIGHTS

        return SHIPPED_WEIGHTS
    where, sep, _ = spec.rpartition(":")
    if not sep or not where:
        return None
    if where.endswith(".py") or "/" in where or "\\" in where:
        return Path(where).expanduser()
    import importlib.util

    try:
        found = importlib.util.find_spec(where)
    except (ImportError, ValueError):
        return None
    return Path(found.origin) if found is not None and found.origin else None


def _set_files(spec: str) -> list[Path]:
    """The data files of a real-data set (a dataset folder's files, a folder's XML files, the
    XML files listed); none for a highway-env world."""
    from marl_edit.env.config import PoolSpec

    out = []
    for p in PoolSpec.parse(resolve_set(spec)).paths:
        path = Path(p).expanduser()
        if path.is_dir() and (path / "manifest.json").is_file():
            from marl_edit.sources.dataset import DATASET_FILES

            out += sorted(path / f for f in DATASET_FILES if (path / f).is_file())
        elif path.is_dir():
            out += sorted(f for f in path.glob("*.xml") if f.is_file())
        elif path.is_file():
            out.append(path)
    return out


def shared_digest(cfg: Config) -> str:
    """What makes two evaluations the same evaluation: n_bases, pool_seed, budget (a folder
    holding a cell of another one is refused)."""
    return _digest(
        {
            "format": VERSION,
            "n_bases": cfg.n_bases,
            "pool_seed": cfg.pool_seed,
            "budget": cfg.budget,
        }
    )


def fingerprints(ctx: _Context, keys) -> tuple[str, dict[tuple, tuple[str, dict]]]:
    """(the evaluation's shared digest, cell key -> (fingerprint, dependencies)): everything a
    cell's numbers depend on (module docstring), the source digest computed once."""
    import marl_edit
    from marl_edit.jobs.generate import default_checkpoint
    from marl_edit.planners.imitation import SHIPPED_WEIGHTS
    from marl_edit.planners.ppo import SHIPPED as PPO_WEIGHTS

    cfg = ctx.cfg
    files = _Files()
    per_cell = {PPO_WEIGHTS.resolve(), SHIPPED_WEIGHTS.resolve(), default_checkpoint().resolve()}
    common = {
        "format": VERSION,
        "metrics": METRICS_VERSION,
        "package": marl_edit.__version__,
        "source": source_digest(),
        "package_data": _package_data_digest(per_cell),
        "device": cfg.device,
        "env": to_dict(ctx.env_cfg),  # the editor checkpoint's: every method's pools and rules
        "il_model": files(SHIPPED_WEIGHTS),  # L2 of every cell, STRIVE's il proxy
    }
    sets: dict[str, dict] = {}
    out = {}
    for key in keys:
        s, p, m, _ = key
        if s not in sets:
            data = _set_files(s)
            sets[s] = {"name": s, "data": _sha256_files(data) if data else None}
        method: dict = {"name": m}
        if m in ctx.editors:
            method.update(checkpoint=files(ctx.editors[m]), env=to_dict(ctx.env_cfgs[m]))
        elif m == AGENT_RANDOM:
            method["env"] = to_dict(ctx.env_cfgs[m])
        elif m in SEARCH_METHODS:
            method["config"] = to_dict(baseline_config(cfg, s, p, m)[1])
        deps = {
            **common,
            "set": sets[s],
            "planner": {"spec": p, "file": files(_planner_file(p))},
            "method": method,
        }
        out[key] = (_digest(deps), deps)
    return shared_digest(cfg), out


def _changed(old: dict | None, new: dict) -> list[str]:
    """The dependencies (top-level keys) in which a stale cell's differ from the current."""
    if not isinstance(old, dict):
        return ["format"]
    return sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k))


def cell_name(set_spec: str, planner: str, method: str, seed: int) -> str:
    return f"{sanitise(set_spec)}__{sanitise(planner)}__{sanitise(method)}__s{seed}"


def _write_suite(folder: Path, res, edits, env_cfg, pool, planner: str, method: str) -> int:
    """Each collision of the cell as a replayable suite entry; returns how many."""
    import tempfile

    from marl_edit.scenario import io as scenario_io

    n = 0
    env_config = to_dict(dataclasses.replace(env_cfg, edits=edits))
    drive = res.drive
    for b in range(res.final.batch_size):
        if not bool(drive.collided[b]) or bool(drive.invalid[b]):
            continue
        log = res.logs[b]
        entry = folder / f"{b:04d}_{sanitise(log.base_id)}"
        entry.mkdir(parents=True, exist_ok=True)
        info = {
            "base_id": log.base_id,
            "pool": str(pool.spec),
            "base_index": b,
            "planner": planner,
            "method": method,
            "collided": True,
            "at_fault": bool(drive.at_fault[b]),
            "first_collision": int(drive.first_collision[b]),
            "collided_with": int(drive.collided_with[b]),
            "invalid": False,
            "env_config": env_config,
            "traffic": env_cfg.traffic_mode.value,
        }
        with tempfile.TemporaryDirectory() as tmp:
            scn = Path(tmp) / "final.scn.safetensors"
            scenario_io.save(res.final.index([b]).to("cpu"), scn)
            from marl_edit.files import atomic_text, atomic_write

            with atomic_write(entry / "final.scn.safetensors") as f:
                f.write(scn.read_bytes())
        atomic_text(entry / "edit_log.json", log.to_json())
        atomic_text(entry / "scenario.json", json.dumps(info, indent=1))
        n += 1
    return n


def run(cfg: Config) -> dict:
    """Run (or resume) every cell, then write the tables and plots; returns the table."""
    from marl_edit.files import atomic_text

    checks.require_device(cfg.device)
    out = checks.writable("out", cfg.out, folder=True)
    shared = shared_digest(cfg)
    cells_dir = out / "cells"
    made = ("table.json", "table.md", "ablation.md", "bars.png", "budget.png", "histograms.png")
    if not cells_dir.is_dir() and any((out / f).exists() for f in (*made, "suites")):
        raise ConfigError(
            f"out: {out} holds eval outputs without their cells/ (not this job's to overwrite); "
            "give a new folder"
        )
    for f in sorted(cells_dir.glob("*.json")) if cells_dir.is_dir() else []:
        if _read_cell(f).get("shared") != shared:
            raise ConfigError(
                f"out: {f} holds a cell of another evaluation (n_bases, pool_seed or budget "
                "differ, or an older cell format); give a new folder (nothing is overwritten)"
            )
    _set_threads(cfg)
    ctx = _Context(cfg)
    todo = [
        (s, p, m, seed)
        for s in cfg.sets
        for p in cfg.planners
        for m in cfg.methods_on(s)
        for seed in cfg.seeds
    ]
    shared, deps = fingerprints(ctx, todo)
    t0 = time.perf_counter()
    from tqdm import tqdm

    done, resumed, stale = {}, 0, {}
    cells_dir.mkdir(parents=True, exist_ok=True)
    with tqdm(total=len(todo), desc="eval", unit="cell", file=sys.stderr, disable=cfg.quiet) as bar:
        left = []
        for key in todo:
            s, p, m, seed = key
            path = cells_dir / f"{cell_name(*key)}.json"
            if not path.is_file():
                left.append(key)
                continue
            got = _read_cell(path)
            if m == "strive" and got.get("proxy") != cfg.strive_proxy(s, p):
                raise ConfigError(
                    f"out: {path} was searched with STRIVE's {got.get('proxy')!r} proxy, this "
                    f"config asks for {cfg.strive_proxy(s, p)!r} (strive_il_proxy_sets); give "
                    "a new folder (nothing is overwritten)"
                )
            if got.get("fingerprint") != deps[key][0]:  # stale: rerun it, never reuse it
                stale[key] = got
                left.append(key)
                continue
            done[key] = got
            resumed += 1
            bar.update()
        stale_report = [
            {"cell": cell_name(*k), "changed": _changed(c.get("depends"), deps[k][1])}
            for k, c in stale.items()
        ]
        replace = {k: c.get("fingerprint") for k, c in stale.items()}
        if cfg.jobs == 1 or len(left) <= 1:
            for key in left:
                bar.set_postfix_str(cell_name(*key))
                done[key] = _run_cell(ctx, key, out, shared, deps[key], replace.get(key))
                bar.update()
        else:
            import concurrent.futures as cf
            import multiprocessing as mp

            with cf.ProcessPoolExecutor(
                max_workers=min(cfg.jobs, len(left)),
                mp_context=mp.get_context("spawn"),
                initializer=_worker_init,
                initargs=(cfg,),
            ) as pool:
                futures = {
                    pool.submit(
                        _worker_cell, key, str(out), shared, deps[key], replace.get(key)
                    ): key
                    for key in left
                }
                try:
                    for fut in cf.as_completed(futures):
                        key = futures[fut]
                        done[key] = fut.result()  # a worker's error is raised here
                        bar.set_postfix_str(cell_name(*key))
                        bar.update()
                except BaseException:  # the finished cells stay; the queued ones are dropped
                    pool.shutdown(wait=True, cancel_futures=True)
                    raise
    cells = [done[key] for key in todo]
    base = {}
    for s in cfg.sets:
        for p in cfg.planners:
            base[f"{s}|{p}"] = _base_rate(ctx, s, p)
    table = {}
    main = cfg.main_methods
    if main:
        table = tables(dataclasses.replace(cfg, ablation=(), ablation_sets=None), cells, base)
    if cfg.ablation:
        sub = dataclasses.replace(
            cfg,
            sets=cfg.ablation_sets or cfg.sets,
            methods=("editor",) if "editor" in cfg.methods else (),
            agent_editor_checkpoint=None,
            ablation_sets=None,
        )
        table["ablation"] = tables(sub, cells, base)
    table.update(
        resumed_cells=resumed,
        stale_cells=stale_report,
        seconds=round(time.perf_counter() - t0, 3),
        out=str(out),
    )
    atomic_text(out / "table.json", json.dumps(table, indent=1))
    if main:
        atomic_text(out / "table.md", markdown(table, main))
    if cfg.ablation:
        rungs = cfg.rungs + (("editor",) if "editor" in cfg.methods else ())  # the full one last
        atomic_text(out / "ablation.md", markdown(table["ablation"], rungs, True))
    plots(table if main else table["ablation"], cells, out)
    return table


def _set_threads(cfg: Config, share: int = 1) -> None:
    import os

    import torch

    n = cfg.threads or (max(1, (os.cpu_count() or 1) // share) if share > 1 else 0)
    if n:
        torch.set_num_threads(n)


def _run_cell(
    ctx: _Context, key: tuple, out: Path, shared: str, dep: tuple, replace: str | None = None
) -> dict:
    """Search, measure and write one cell (``cells/<name>.json`` last, atomically; its suite
    folder emptied first). ``dep``: its (fingerprint, dependencies); ``replace``: the
    fingerprint of the stale cell it replaces. A cell that another process into the same folder
    finished meanwhile is read, not run again."""
    import shutil

    from marl_edit.files import atomic_text

    s, p, m, seed = key
    fp, deps = dep
    name = cell_name(*key)
    path = out / "cells" / f"{name}.json"
    if path.is_file():
        got = _read_cell(path)
        if got.get("shared") == shared and got.get("fingerprint") == fp:
            if m != "strive" or got.get("proxy") == ctx.cfg.strive_proxy(s, p):
                return got
        if replace is None or got.get("fingerprint") != replace:
            raise ConfigError(
                f"out: {path} appeared meanwhile from another evaluation; give a new folder"
            )
    t = time.perf_counter()
    res, edits, env_cfg, pool = _search(ctx, s, p, m, seed)
    cell = measure(pool.scenarios, res, ctx.il_model(), edits.undrivable)
    cell.update(set=s, planner=p, method=m, seed=seed, wall_s=round(time.perf_counter() - t, 3))
    if m == "strive":
        cell["proxy"] = ctx.cfg.strive_proxy(s, p)
    if m == "advsim":
        from marl_edit.baselines.advsim import split_budget

        P, G = split_budget(ctx.cfg.budget, deps["method"]["config"]["population"])
        cell.update(population=P, generations=G)
    if m in EDITOR_METHODS or m in ctx.editors:
        cell["ops"] = op_names(env_cfg)
    shutil.rmtree(out / "suites" / name, ignore_errors=True)  # a stale cell's old entries
    cell["suite"] = _write_suite(out / "suites" / name, res, edits, env_cfg, pool, p, m)
    cell.update(format=FORMAT, version=VERSION, shared=shared, fingerprint=fp, depends=deps)
    atomic_text(path, json.dumps(cell, indent=1))  # done only now
    return cell


_WORKER: dict = {}


def _worker_init(cfg: Config) -> None:
    """A ``jobs`` worker: its own threads share of the cores and its own context."""
    _set_threads(cfg, share=cfg.jobs)
    _WORKER["ctx"] = _Context(cfg)


def _worker_cell(key: tuple, out: str, shared: str, dep: tuple, replace: str | None) -> dict:
    return _run_cell(_WORKER["ctx"], key, Path(out), shared, dep, replace)


def _read_cell(path: Path) -> dict:
    try:
        d = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise ConfigError(
            f"out: {path} is not a readable cell ({e}); remove it to rerun it"
        ) from None
    if not isinstance(d, dict) or d.get("format") != FORMAT:
        raise ConfigError(f"out: {path} is not an eval cell (format {FORMAT!r} expected)")
    return d


def _base_rate(ctx: _Context, set_spec: str, planner: str) -> dict:
    """The planner's unedited drives of the set's bases (no rollout budget is charged)."""
    from marl_edit.jobs.stress import base_drives, rates

    env_cfg, pool = ctx.pool(set_spec)
    rows = base_drives(pool, ctx.planner(planner), env_cfg.traffic_mode)
    return rates(rows)


# ----------------------------------------------------------------------------- tables
def _mean_sd(xs: list) -> tuple[float | None, float | None]:
    xs = [x for x in xs if x is not None and not (isinstance(x, float) and math.isnan(x))]
    if not xs:
        return None, None
    m = sum(xs) / len(xs)
    sd = math.sqrt(sum((x - m) ** 2 for x in xs) / (len(xs) - 1)) if len(xs) > 1 else 0.0
    return m, sd


def _wilson_over_bases(rate: float | None, n: int) -> list[float] | None:
    """95 % Wilson interval of a rate over ``n`` bases (each base's outcome may be a mean over
    seeds, in [0, 1]: the interval of k = rate n of n), rounded; None without a rate."""
    from marl_edit.metrics import wilson_interval

    if rate is None or n <= 0:
        return None
    return [round(x, 6) for x in wilson_interval(rate * n, n)]


def _share(k: int, n: int) -> dict:
    return {"share": k / n if n else None, "k": k, "n": n}


def _summary(group: list[dict]) -> dict:
    """One (set, planner, method) over its seeds: the at-fault and collision rates pooled over
    the seeds with a Wilson interval over the bases (module docstring), the other numbers'
    mean and sample spread over the seeds, the counts summed."""
    keys = {
        "at_fault": lambda c: c["at_fault"],
        "collision": lambda c: c["collision"],
        "l2_il": lambda c: c["l2_il"],
        "l2_il_rows": lambda c: c.get("l2_il_rows"),
        "l2_il_base": lambda c: c.get("l2_il_base"),
        "l2_av_il": lambda c: c.get("l2_av_il"),
        "jsd_speed": lambda c: (c["jsd"] or {}).get("speed"),
        "jsd_accel": lambda c: (c["jsd"] or {}).get("accel"),
        "jsd_jerk": lambda c: (c["jsd"] or {}).get("jerk"),
        "violations": lambda c: c["violations"],
        "region_finals": lambda c: c["region_finals"],
        "rollouts": lambda c: c["rollouts"],
        "wall_s": lambda c: c["wall_s"],
        "infeasible": lambda c: c["infeasible"],
    }
    out = {"seeds": len(group)}
    for k, f in keys.items():
        m, sd = _mean_sd([f(c) for c in group])
        out[k] = {"mean": m, "sd": sd}
    finals = sum(c["bases"] for c in group)
    bases = max((c["bases"] for c in group), default=0)  # every seed edits the same bases
    out.update(bases=bases, finals=finals)
    for k in ("at_fault", "collision"):
        n = sum(c[f"{k}_n"] for c in group)
        out[f"{k}_n"] = n
        out[k]["pooled"] = n / finals if finals else None
        out[f"{k}_ci"] = _wilson_over_bases(out[k]["pooled"], bases)
        out[f"{k}_region"] = _share(sum(c[f"{k}_region_n"] for c in group), n)
    out["region_finals_n"] = sum(c["region_finals_n"] for c in group)
    out["l2_il_finals"] = sum(c["l2_il_rows"] for c in group)
    gens = sorted({c["generations"] for c in group if "generations" in c})
    if gens:
        out["generations"] = gens
        out["population"] = sorted({c["population"] for c in group})
    curves = [c["budget_curve"] for c in group]
    out["budget_curve"] = [sum(v) / len(v) for v in zip(*curves, strict=True)]
    return out


def tables(cfg: Config, cells: list[dict], base: dict) -> dict:
    """Per (set, planner): every method's summary and the base rate; plus every method averaged
    over the (set, planner) blocks (the paper's Table I shape) and the ordering checks."""
    blocks = {}
    for s in cfg.sets:
        for p in cfg.planners:
            key = f"{s}|{p}"
            rows = {}
            for m in cfg.all_methods:
                group = [c for c in cells if (c["set"], c["planner"], c["method"]) == (s, p, m)]
                rows[m] = _summary(group)
            blocks[key] = {"set": s, "planner": p, "base": base[key], "methods": rows}
    overall = {}
    for m in cfg.all_methods:
        rows = [b["methods"][m] for b in blocks.values()]
        o = overall[m] = {}
        for k in (
            "at_fault",
            "collision",
            "l2_il",
            "jsd_speed",
            "jsd_accel",
            "jsd_jerk",
            "violations",
            "region_finals",
            "rollouts",
            "wall_s",
        ):
            o[k] = _mean_sd([r[k]["mean"] for r in rows])[0]
        o["bases"] = sum(r["bases"] for r in rows)  # over all blocks' bases
        o["finals"] = sum(r["finals"] for r in rows)
        for k in ("at_fault", "collision"):
            o[f"{k}_n"] = sum(r[f"{k}_n"] for r in rows)
            pooled = sum(r[k]["pooled"] * r["bases"] for r in rows if r[k]["pooled"] is not None)
            o[f"{k}_ci"] = _wilson_over_bases(
                pooled / o["bases"] if o["bases"] else None, o["bases"]
            )
            o[f"{k}_region"] = {
                "share": _mean_sd([r[f"{k}_region"]["share"] for r in rows])[0],
                "k": sum(r[f"{k}_region"]["k"] for r in rows),
                "n": sum(r[f"{k}_region"]["n"] for r in rows),
            }
        o["region_finals_n"] = sum(r["region_finals_n"] for r in rows)
        o["l2_il_finals"] = sum(r["l2_il_finals"] for r in rows)
        gens = sorted({g for r in rows for g in r.get("generations", [])})
        if gens:
            o["generations"] = gens
            o["population"] = sorted({x for r in rows for x in r["population"]})
    return {
        "budget": cfg.budget,
        "n_bases": cfg.n_bases,
        "seeds": list(cfg.seeds),
        "intervals": (
            "at_fault_ci / collision_ci: 95 % Wilson over the bases, each base's outcome "
            "averaged over the seeds (n = a block's bases; overall: all its blocks' bases)"
        ),
        "blocks": blocks,
        "overall": overall,
        "ordering": ordering(overall, cfg.main_methods),
        "ablation_ordering": ablation_ordering(overall, cfg.rungs),
    }


def ordering(overall: dict, methods: tuple[str, ...]) -> dict:
    """Like with like (:data:`LIKE_FOR_LIKE`): does the editor find more at-fault collisions,
    with more plausible finals (lower summed JSD, lower L2), than ``random`` (the same
    operations); does ``editor-agents`` than ``random-agents``, BO, AdvSim and STRIVE (agent
    edits only)? Only the methods among ``methods``."""

    def jsd(m):
        v = [overall[m][k] for k in ("jsd_speed", "jsd_accel", "jsd_jerk")]
        return None if any(x is None for x in v) else sum(v)

    out = {}
    for lead, rivals in LIKE_FOR_LIKE.items():
        others = [m for m in rivals if m in methods]
        if lead not in methods or not others:
            continue
        af = overall[lead]["at_fault"]
        j = jsd(lead)
        l2 = overall[lead]["l2_il"]
        out[lead] = {
            "against": others,
            "highest_at_fault": all(
                af is not None and (overall[m]["at_fault"] or 0.0) < af for m in others
            ),
            "lowest_jsd": j is not None and all(jsd(m) is None or j < jsd(m) for m in others),
            "lowest_l2": l2 is not None
            and all(overall[m]["l2_il"] is None or l2 < overall[m]["l2_il"] for m in others),
        }
    return out


def ablation_ordering(overall: dict, rungs: tuple[str, ...]) -> dict:
    """Does each rung of the ablation (in the config's order) find more at-fault collisions
    than the one before it?"""
    if len(rungs) < 2:
        return {}
    af = [overall[r]["at_fault"] for r in rungs]
    steps = {
        f"{a}->{b}": x is not None and y is not None and y > x
        for a, b, x, y in zip(rungs, rungs[1:], af, af[1:], strict=False)
    }
    return {"steps": steps, "each_step_helps": all(steps.values())}


def _pct(x) -> str:
    return "-" if x is None else f"{x * 100:.1f} %"


def _pm(d: dict, scale: float = 1.0, nd: int = 1) -> str:
    if d["mean"] is None:
        return "-"
    return f"{d['mean'] * scale:.{nd}f} ± {d['sd'] * scale:.{nd}f}"


def _rate_ci(rate, ci) -> str:
    """A rate [%] and its interval over bases."""
    if rate is None:
        return "-"
    iv = "" if ci is None else f" [{ci[0] * 100:.1f}, {ci[1] * 100:.1f}]"
    return f"{rate * 100:.1f}{iv}"


def _of(share: dict) -> str:
    """A share of failures [%] with its counts."""
    x = "-" if share["share"] is None else f"{share['share'] * 100:.1f}"
    return f"{x} ({share['k']}/{share['n']})"


def _num(x, scale=1.0, nd=1) -> str:
    return "-" if x is None else f"{x * scale:.{nd}f}"


def markdown(t: dict, methods, ablation: bool = False) -> str:
    """``table.md`` (or ``ablation.md``): one block per (set, planner), then the average."""
    head = (
        "| method | at-fault % [95 % CI] | collision % [95 % CI] | L2 to IL [m] (n finals) "
        "| JSD v | JSD a | JSD j | violations % | Undrivable finals % (n) "
        "| region hits: at fault % (k/n) | region hits: all % (k/n) | infeasible | rollouts "
        "| wall s |"
    )
    sep = "|" + "---|" * 14
    title = "Ablation" if ablation else "Scenario search"
    lines = [
        f"# {title}: {t['n_bases']} bases per set, {t['budget']} planner rollouts per base, "
        f"seeds {t['seeds']}",
        "",
        "At-fault and collision rates: pooled over the seeds, [95 % Wilson interval over the "
        "bases: each base's outcome averaged over the seeds, n = the block's bases; in the "
        "average, the bases of all the blocks]. L2 to IL: over the finals that changed a "
        "vehicle (n: how many, summed over the seeds). Region hits: the share of the at-fault "
        "failures (and of all collisions) whose first hit is an Undrivable region, pooled over "
        "the seeds. The other columns: mean ± sd over the seeds; in the average, the mean over "
        "the blocks.",
        "",
    ]
    for b in t["blocks"].values():
        base = b["base"]
        l2b = next(iter(b["methods"].values()))["l2_il_base"]["mean"]
        l2b = "-" if l2b is None else f"{l2b:.2f} m"
        lines += [
            f"## {b['set']}, planner {b['planner']}",
            "",
            f"Unedited bases: at fault {_pct(base['at_fault_rate'])} ({base['at_fault']}/"
            f"{base['valid']}), all collisions {_pct(base['collision_rate'])}; their own "
            f"vehicles' L2 to IL {l2b}.",
            "",
            head,
            sep,
        ]
        for m in methods:
            r = b["methods"][m]
            lines.append(
                f"| {m} | {_rate_ci(r['at_fault']['pooled'], r['at_fault_ci'])} "
                f"| {_rate_ci(r['collision']['pooled'], r['collision_ci'])} "
                f"| {_pm(r['l2_il'], 1, 2)} ({r['l2_il_finals']} of {r['finals']}) "
                f"| {_pm(r['jsd_speed'], 1, 3)} "
                f"| {_pm(r['jsd_accel'], 1, 3)} | {_pm(r['jsd_jerk'], 1, 3)} "
                f"| {_pm(r['violations'], 100)} "
                f"| {_pm(r['region_finals'], 100)} ({r['region_finals_n']}) "
                f"| {_of(r['at_fault_region'])} | {_of(r['collision_region'])} "
                f"| {_pm(r['infeasible'], 1, 1)} "
                f"| {_pm(r['rollouts'], 1, 0)} | {_pm(r['wall_s'], 1, 1)} |"
            )
        lines.append("")
    lines += ["## Average over the blocks", "", head, sep]
    for m in methods:
        o = t["overall"][m]
        lines.append(
            f"| {m} | {_rate_ci(o['at_fault'], o['at_fault_ci'])} "
            f"| {_rate_ci(o['collision'], o['collision_ci'])} "
            f"| {_num(o['l2_il'], 1, 2)} ({o['l2_il_finals']} of {o['finals']}) "
            f"| {_num(o['jsd_speed'], 1, 3)} | {_num(o['jsd_accel'], 1, 3)} "
            f"| {_num(o['jsd_jerk'], 1, 3)} | {_num(o['violations'], 100)} "
            f"| {_num(o['region_finals'], 100)} ({o['region_finals_n']}) "
            f"| {_of(o['at_fault_region'])} | {_of(o['collision_region'])} | - "
            f"| {_num(o['rollouts'], 1, 0)} | {_num(o['wall_s'], 1, 1)} |"
        )
    notes = []
    for m in methods:
        o = t["overall"][m]
        if "generations" not in o:
            continue
        gens, pops = o["generations"], o["population"]
        notes.append(
            f"- {m}: population {', '.join(map(str, pops))} x {', '.join(map(str, gens))} "
            f"generations per base (budget {t['budget']})"
        )
        if min(gens) < ADVSIM_GENERATIONS:
            notes.append(
                f"- {m}: fewer than {ADVSIM_GENERATIONS} generations in some cells (a budget of "
                f"{t['budget']} rollouts per base buys {min(gens)}): its cross-entropy search "
                "never refits there, its finals are one draw of random perturbations"
            )
    if not ablation:
        for lead, o in t["ordering"].items():
            what = "the same operations" if lead == "editor" else "agent edits only"
            yes = {True: "yes", False: "no"}
            notes.append(
                f"- {lead} vs {', '.join(o['against'])} ({what}): highest at-fault rate "
                f"{yes[o['highest_at_fault']]}; lowest summed JSD {yes[o['lowest_jsd']]}; "
                f"lowest L2 to IL {yes[o['lowest_l2']]}"
            )
    if ablation and t.get("ablation_ordering"):
        o = t["ablation_ordering"]
        steps = ", ".join(f"{k} {'yes' if v else 'no'}" for k, v in o["steps"].items())
        notes.append(f"- each rung finds more at-fault collisions than the last: {steps}")
    if notes:
        lines += ["", *notes]
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------- plots
def plots(t: dict, cells: list[dict], out: Path) -> None:
    """``bars.png`` (at-fault % per block and method, 95 % Wilson interval over the bases), ``budget.png`` (at-fault
    share vs rollouts per base) and ``histograms.png`` (speed / accel / jerk of each method's
    finals against the bases, the first seed of the first planner per set)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from marl_edit.files import atomic_with

    methods = list(next(iter(t["blocks"].values()))["methods"])
    blocks = list(t["blocks"].values())
    fig, ax = plt.subplots(figsize=(max(6, 1.6 * len(blocks) * len(methods) / 3), 4))
    w = 0.8 / len(methods)
    for j, m in enumerate(methods):
        xs = [i + j * w for i in range(len(blocks))]
        rows = [b["methods"][m] for b in blocks]
        ys = [(r["at_fault"]["pooled"] or 0) * 100 for r in rows]
        cis = [r["at_fault_ci"] or [0.0, 0.0] for r in rows]
        es = [  # the 95 % Wilson interval over the bases
            [max(0.0, y - lo * 100) for y, (lo, _) in zip(ys, cis, strict=True)],
            [max(0.0, hi * 100 - y) for y, (_, hi) in zip(ys, cis, strict=True)],
        ]
        ax.bar(xs, ys, w, yerr=es, capsize=3, label=m)
    ax.set_xticks([i + 0.4 - w / 2 for i in range(len(blocks))])
    ax.set_xticklabels([f"{b['set']}\n{b['planner']}" for b in blocks], fontsize=8)
    ax.set_ylabel("at-fault collisions [% of bases, 95 % CI over bases]")
    ax.legend(fontsize=8)
    fig.tight_layout()
    atomic_with(out / "bars.png", lambda p: fig.savefig(p, format="png", dpi=110))
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(6, 4))
    for m in methods:
        curves = [b["methods"][m]["budget_curve"] for b in blocks]
        mean = [sum(v) / len(v) * 100 for v in zip(*curves, strict=True)]
        ax.plot(range(1, len(mean) + 1), mean, marker="o", label=m)
    ax.set_xlabel("planner rollouts per base")
    ax.set_ylabel("bases with an at-fault collision found [%]")
    ax.legend(fontsize=8)
    fig.tight_layout()
    atomic_with(out / "budget.png", lambda p: fig.savefig(p, format="png", dpi=110))
    plt.close(fig)

    sets = list(dict.fromkeys(b["set"] for b in blocks))
    qs = ("speed", "accel", "jerk")
    fig, axes = plt.subplots(len(sets), 3, figsize=(12, 3 * len(sets)), squeeze=False)
    for i, s in enumerate(sets):
        first = [c for c in cells if c["set"] == s and c["histograms"]]
        for k, q in enumerate(qs):
            ax = axes[i][k]
            drawn_base = False
            for m in methods:
                cs = [c for c in first if c["method"] == m]
                if not cs:
                    continue
                h = cs[0]["histograms"][q]
                e = h["edges"]
                mids = [(a + b) / 2 for a, b in zip(e[:-1], e[1:], strict=True)]
                if not drawn_base:
                    ax.plot(mids, _norm(h["base"]), "k--", label="bases")
                    drawn_base = True
                ax.plot(mids, _norm(h["final"]), label=m)
            ax.set_title(f"{s}: {q}", fontsize=9)
            ax.set_yscale("log")
            if i == 0 and k == 0:
                ax.legend(fontsize=7)
    fig.tight_layout()
    atomic_with(out / "histograms.png", lambda p: fig.savefig(p, format="png", dpi=100))
    plt.close(fig)


def _norm(h: list) -> list:
    tot = sum(h) or 1
    return [max(x / tot, 1e-6) for x in h]


def report(t: dict) -> str:
    main = t if "blocks" in t else t["ablation"]  # an ablation-only config has no main table
    lines = [
        f"eval: {len(main['blocks'])} blocks, budget {main['budget']}, {t['seconds']} s "
        f"({t['resumed_cells']} cells resumed); {t['out']}/"
        f"{'table.md' if 'blocks' in t else 'ablation.md'}"
    ]
    overall = dict(t.get("overall", {}))
    overall.update((t.get("ablation") or {}).get("overall", {}))
    for m, o in overall.items():
        af = "-" if o["at_fault"] is None else f"{o['at_fault'] * 100:.1f} %"
        lines.append(f"  {m:<13} at fault {af}, rollouts {o['rollouts']}")
    for c in t.get("stale_cells", []):
        lines.append(f"  rerun stale cell {c['cell']} (changed: {', '.join(c['changed'])})")
    return "\n".join(lines)
