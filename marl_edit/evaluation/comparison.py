"""Every scenario-search method on the same bases, planners and rollout budget (the paper's
Table I): the evaluation's config (:class:`ComparisonConfig`), its sets, the shared context of a
run (pools, planners, editor actors, the IL model), and one cell's search (:func:`search_cell`:
a baseline through :mod:`marl_edit.search.registry`, an editor through
:func:`~marl_edit.search.editor.editor_search`) and base rate. ``marl-edit eval`` documents
what a cell is and what it measures.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from marl_edit.config import ConfigError
from marl_edit.config.fields import MAX_EPISODES, MAX_POOL, check_int
from marl_edit.search.registry import METHODS as BASELINES

METRICS_VERSION = 3
"""Bumped when what a cell measures changes (2: L2 of the edited agents; 3: the region hits,
counts and per-base outcomes, AdvSim's population), so old cells rerun."""
AGENT_EDITOR = "editor-agents"
"""The agent-only editor's row (``agent_editor_checkpoint``)."""
AGENT_RANDOM = "random-agents"
EDITOR_METHODS = ("editor", "random", AGENT_EDITOR, AGENT_RANDOM)
"""Methods that run :func:`~marl_edit.search.editor.editor_search` (the ablation rungs too)."""
RANDOM_METHODS = ("random", AGENT_RANDOM)
"""Uniform-random editors (no actor)."""
SEARCH_METHODS = tuple(BASELINES)
"""Search baselines (:data:`marl_edit.search.registry.METHODS`, their default configs)."""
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
FORMAT = "marl-edit eval cell"
VERSION = 2


@dataclasses.dataclass(frozen=True)
class ComparisonConfig:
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
        from marl_edit.planners.loader import check_planner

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
        check_int("n_bases", self.n_bases, 1, high=MAX_POOL)
        check_int("pool_seed", self.pool_seed, 0)
        check_int("budget", self.budget, 1, high=MAX_EPISODES)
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


class Context:
    """What the cells share: the editor's env config, its actor, pools, planners, IL model."""

    def __init__(self, cfg: ComparisonConfig):
        from marl_edit.config import build
        from marl_edit.env import EnvConfig
        from marl_edit.models import editor_weights
        from marl_edit.search.editors import checkpoint_path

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
            try:
                self.env_cfgs[name] = build(EnvConfig, ck["env"], "env")
            except ConfigError as e:  # the file first, then the key (not a key with a path in it)
                raise ConfigError(f"{fields[name]}: {path}: {e}") from None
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
            from marl_edit.models import editor_weights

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


def baseline_config(cfg: ComparisonConfig, set_spec: str, planner_spec: str, method: str):
    """(registry method, config) of search baseline ``method`` in a cell: its defaults,
    STRIVE's proxy (:meth:`Config.strive_proxy`), AdvSim's population cut to the budget
    (:data:`ADVSIM_GENERATIONS`)."""
    m = BASELINES[method]
    config = m.default_config()
    if method == "strive" and cfg.strive_proxy(set_spec, planner_spec) == "il":
        config = dataclasses.replace(config, proxy="il")  # the planner is differentiable
    if method == "advsim":
        pop = m.load().population_for(cfg.budget, config.population, ADVSIM_GENERATIONS)
        config = dataclasses.replace(config, population=pop)
    return m, config


def search_cell(ctx: Context, set_spec: str, planner_spec: str, method: str, seed: int):
    """(SearchResult, the EditConfig its logs replay with, bases, pool) of one cell."""
    import torch

    from marl_edit.search.common import SearchProblem
    from marl_edit.search.editor import editor_search

    env_cfg, pool = ctx.pool(set_spec)
    planner = ctx.planner(planner_spec)
    if method in SEARCH_METHODS:
        m, config = baseline_config(ctx.cfg, set_spec, planner_spec, method)
        bases, geom = pool.rows(torch.arange(pool.size))
        problem = SearchProblem(
            bases,
            geom,
            planner,
            budget=ctx.cfg.budget,
            seed=seed,
            traffic=env_cfg.traffic_mode,
            edits=env_cfg.edits,
            base_ids=[_base_id(pool, i) for i in range(pool.size)],
        )
        extra = {}
        if method == "strive" and config.proxy == "il":
            extra["il_model"] = ctx.il_model()
        res = m.search(problem, config, **extra)
        return res, m.edit_config(env_cfg.edits, config), env_cfg, pool
    env_cfg = ctx.set_config(set_spec, method)
    actor = ctx.actor(method, env_cfg, pool)
    res = editor_search(env_cfg, pool, planner, actor, budget=ctx.cfg.budget, seed=seed)
    return res, env_cfg.edits, env_cfg, pool


def _base_id(pool, i: int) -> str:
    ids = pool.scenarios.scenario_id
    return ids[i] if ids else f"{pool.spec}#{i}"


def base_rate(ctx: Context, set_spec: str, planner: str) -> dict:
    """The planner's unedited drives of the set's bases (no rollout budget is charged)."""
    from marl_edit.evaluation.measure import base_drives
    from marl_edit.evaluation.stats import DriveRates

    env_cfg, pool = ctx.pool(set_spec)
    rows = base_drives(pool, ctx.planner(planner), env_cfg.traffic_mode)
    return DriveRates.of(rows).to_json()
