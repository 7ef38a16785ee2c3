"""``marl-edit cotrain``: the editor and the ``ppo`` planner learn in turn (robustness training).

Each round, ``editor_iterations`` PPO iterations of the editor against the planner (frozen),
then ``planner_iterations`` of the planner on a buffer of the editor's final scenarios mixed
with base scenes (and, with ``normal_share``, drives in normal traffic), the editor frozen:
:class:`marl_edit.training.cotrain.CoTrainer`, whose docstring gives the method. This job
checks the config, resumes, and writes the report.

Before training, and after it, the planner is measured (:mod:`marl_edit.evaluation.drives`) on:

- the **held-out adversarial suite**: ``heldout_episodes`` final scenarios of the *initial*
  editor (sampled actions, episode seed ``heldout_seed``, disjoint from the training rounds'
  seeds ``env.seed + r``, on the base scenes of pool seed ``heldout_pool_seed``, not the
  training pool's) against the *initial* planner, all of them, not only failing ones;
  saved once to ``output/heldout_suite.scn.safetensors`` and driven closed-loop in the editor's
  traffic mode (at-fault rate with a 95 % Wilson interval);
- **normal traffic**: highway-env ``highway-v0`` reset states of seeds ``normal_seed ..
  normal_seed + normal_episodes - 1`` (``planners.highway_env.initial_scenarios``; the shipped
  planner trained on seeds 100000 ..), reactive IDM/MOBIL traffic, ``normal_horizon`` steps, as
  ``marl-edit pretrain planner-ppo`` trains and evaluates (collision rate, at-fault rate, mean
  AV speed over the steps driven), saved to ``output/normal_suite.scn.safetensors``.

Outputs in ``output``: ``editor.pt`` (:mod:`marl_edit.models.editor_weights`), ``planner_ppo.pt``
(:func:`marl_edit.planners.ppo.save_weights`; ``marl-edit`` can drive it through a plug-in or
``PPOPlanner.from_file``), ``checkpoint-cotrain.pt`` after every round
(:mod:`marl_edit.checkpoint`: both actors and critics, both optimizers and adaptive learning
rates, iteration counters, the buffer, torch's and the mix generator, the history; re-running the
same config on the same output continues after the last finished round; another config is
refused naming the field; ``rounds`` may grow), ``tb/editor`` and ``tb/planner`` (rsl-rl's
TensorBoard), ``recordings/`` (editor episodes per ``recording``, by default the collisions of
the last round), ``report.json`` and ``report.md``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
from pathlib import Path

from marl_edit import checkpoint
from marl_edit.config import ConfigError
from marl_edit.config.fields import check_in_range, check_int
from marl_edit.env.config import EnvConfig
from marl_edit.files import atomic_text
from marl_edit.jobs import checks, outputs
from marl_edit.jobs.choices import RecordConfig
from marl_edit.models.editor_weights import PolicyConfig
from marl_edit.record.policy import RecordMode
from marl_edit.training.cotrain import (
    NAME,
    NORMAL_FILE,
    SUITE_FILE,
    CoTrainer,
    CoTraining,
    measures_line,
)
from marl_edit.training.ppo import PPOConfig, rsl_rl_prints

REPORT_FORMAT = "marl-edit cotrain report"
REPORT_VERSION = 1
"""Of ``report.json`` (its keys before the header are version 1's)."""
NOT_FINGERPRINTED = ("rounds", "output", "progress", "device", "recording")
"""Config fields a resumed run may change."""
TARGET_REDUCTION = 0.20
"""Acceptance: relative drop of the held-out at-fault rate."""
NORMAL_TOLERANCE = 0.10
"""Acceptance: normal-traffic collision rate and mean speed within this share of before."""


@dataclasses.dataclass(frozen=True)
class Config:
    """Co-train the editor and the PPO planner in alternating rounds."""

    rounds: int = 4
    """Editor phase + planner phase pairs (more on a resumed run)."""
    editor_iterations: int = 2
    """K_e: editor PPO iterations per round (planner frozen)."""
    planner_iterations: int = 8
    """K_p: planner PPO iterations per round (editor frozen)."""
    seed: int = 0
    """Seeds torch (critics' init, sampling, minibatches) and the buffer mix."""
    planner: str = "ppo"
    """The planner to co-train: ``ppo`` (the shipped weights) or a ``planner_ppo.pt`` file."""
    editor: str = "default"
    """The editor checkpoint whose weights start the editor (``default`` = the shipped one)."""
    heldout_episodes: int = 128
    """Final scenarios of the initial editor in the held-out adversarial suite."""
    heldout_seed: int = 900_000
    """Episode seed of the held-out suite (outside the training rounds' ``env.seed + r``)."""
    heldout_pool_seed: int = 1000
    """Pool seed of the held-out suite's base scenes: other scenes than the training pool's
    (``env.pool_seed``); highway-env pools only (a real-data pool keeps its windows)."""
    normal_episodes: int = 64
    """highway-v0 reset states of the normal-traffic measurement."""
    normal_seed: int = 50_000
    """Their first highway-env seed."""
    normal_horizon: int = 200
    """0.1 s steps per normal-traffic drive."""
    base_share: float = 0.5
    """Share of base (unedited) rows among the rows added to the planner's buffer."""
    normal_share: float = 0.0
    """Share of the planner's parallel drives that run the planner's own pretraining setting
    instead of the buffer: highway-v0 reset states (``normal_pool_size`` of them from seed
    100000 on, as ``marl-edit pretrain planner-ppo``) in reactive IDM/MOBIL traffic for
    ``normal_horizon`` steps (:class:`~marl_edit.env.mixed.MixedPlannerEnv`)."""
    normal_pool_size: int = 128
    """highway-v0 reset states of those drives."""
    buffer_capacity: int = 2048
    """Rows of the planner's ScenarioBuffer."""
    planner_num_envs: int = 64
    """Parallel drives of the planner's env."""
    output: str | None = None
    """Output folder; None = ``$MARL_EDIT_CACHE/train/cotrain``."""
    device: str = "cpu"
    threads: int = 1
    """torch CPU threads (0: torch's default; the same count gives the same weights)."""
    progress: bool = True
    """One line per phase on stderr."""
    env: EnvConfig = EnvConfig(pool="highway", pool_size=64, num_envs=64, max_edits=6)
    """The editing env (pool, edits, reward, traffic); the planner's env shares its pool and
    traffic mode."""
    editor_ppo: PPOConfig = PPOConfig()
    policy: PolicyConfig = PolicyConfig()
    """The editor's architecture (must match ``editor``'s)."""
    planner_ppo: PPOConfig = PPOConfig(
        num_steps_per_env=16, num_learning_epochs=5, learning_rate=1e-4, gamma=0.95
    )
    """The planner's PPO; ``num_steps_per_env`` counts decisions."""
    recording: RecordConfig = RecordConfig(mode=RecordMode.COLLISIONS)
    """Which editor episodes of the last round are recorded; dir None = ``output/recordings``."""
    record_all_rounds: bool = False
    """Record per ``recording`` in every round, not only the last."""

    def __post_init__(self):
        for name, lo in (
            ("rounds", 1),
            ("editor_iterations", 1),
            ("planner_iterations", 1),
            ("seed", 0),
            ("heldout_episodes", 1),
            ("heldout_seed", 0),
            ("heldout_pool_seed", 0),
            ("normal_episodes", 1),
            ("normal_seed", 0),
            ("normal_horizon", 1),
            ("buffer_capacity", 1),
            ("normal_pool_size", 1),
            ("planner_num_envs", 1),
            ("threads", 0),
        ):
            check_int(name, getattr(self, name), lo)
        check_in_range("base_share", self.base_share, 0.0, 0.95)
        check_in_range("normal_share", self.normal_share, 0.0, 0.9)
        n_normal = self.normal_drives
        if n_normal and n_normal >= self.planner_num_envs:
            raise ConfigError(
                f"normal_share ({self.normal_share}) leaves no buffer drive of the "
                f"{self.planner_num_envs} planner_num_envs"
            )
        if not isinstance(self.planner, str) or not self.planner.strip():
            raise ConfigError(f"planner: give ppo or a planner_ppo.pt file, got {self.planner!r}")
        if self.planner != "ppo" and not Path(self.planner).expanduser().is_file():
            raise ConfigError(f"planner: no such weights file {self.planner!r} (or give ppo)")
        if not isinstance(self.editor, str) or not self.editor.strip():
            raise ConfigError(f"editor: give default or an editor checkpoint, got {self.editor!r}")
        if self.env.seed <= self.heldout_seed < self.env.seed + self.rounds:
            raise ConfigError(
                f"heldout_seed ({self.heldout_seed}) is a training round's episode seed "
                f"(env.seed + r = {self.env.seed} .. {self.env.seed + self.rounds - 1})"
            )
        for name, ppo, n in (
            ("editor_ppo", self.editor_ppo, self.env.num_envs),
            ("planner_ppo", self.planner_ppo, self.planner_num_envs),
        ):
            if n * ppo.num_steps_per_env < ppo.num_mini_batches:
                raise ConfigError(
                    f"{name}.num_mini_batches ({ppo.num_mini_batches}) exceeds the rollout "
                    f"({n * ppo.num_steps_per_env} samples)"
                )

    @property
    def normal_drives(self) -> int:
        """Planner drives in normal traffic (the rest drive the buffer)."""
        return int(round(self.normal_share * self.planner_num_envs))

    def output_dir(self) -> Path:
        if self.output is not None:
            return Path(self.output).expanduser()
        from marl_edit.sources.highway import default_cache_dir

        return default_cache_dir() / "train" / NAME


def _log(cfg: Config, text: str) -> None:
    if cfg.progress:
        print(f"{NAME}: {text}", file=sys.stderr, flush=True)


def run(cfg: Config) -> dict:
    """Co-train (or resume); returns the report. ``output`` must be new, empty or a folder of
    this job (:mod:`marl_edit.jobs.outputs`)."""
    checks.require_device(cfg.device)
    rec_dir = cfg.recording.dir
    with outputs.claimed_with(
        "output", cfg.output_dir(), NAME, record_dir=rec_dir, legacy=LEGACY
    ) as claim:
        return _cotrain(cfg, claim.path)


LEGACY = outputs.legacy_holding(
    f"checkpoint-{NAME}.pt",
    (
        f"checkpoint-{NAME}.pt",
        "editor.pt",
        "planner_*",
        "*.scn.safetensors",
        "tb",
        "recordings",
        "report.json",
        "report.md",
    ),
)
"""An ``output`` of this job from before output manifests (:mod:`marl_edit.jobs.outputs`)."""


def _cotrain(cfg: Config, out: Path) -> dict:
    """:func:`run` in its claimed folder ``out``."""
    import torch

    fp = checkpoint.fingerprint(cfg, exclude=NOT_FINGERPRINTED)
    ck_path = out / f"checkpoint-{NAME}.pt"
    ck = checkpoint.load(ck_path, name=NAME, fingerprint=fp) if ck_path.is_file() else None
    threads = torch.get_num_threads()
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    try:
        out.mkdir(parents=True, exist_ok=True)
        with rsl_rl_prints(cfg.progress):
            trainer = CoTrainer(cfg, out, ck_path, fp, ck, log=lambda s: _log(cfg, s))
            result = trainer.train()
    finally:
        torch.set_num_threads(threads)
    rep = _report(cfg, result, out)
    rep["files"] = {
        "planner": str(result.planner),
        "editor": str(result.editor),
        "checkpoint": str(ck_path),
        "heldout_suite": str(out / SUITE_FILE),
        "normal_suite": str(out / NORMAL_FILE),
        "tensorboard": [str(out / "tb" / "editor"), str(out / "tb" / "planner")],
        "recordings": [str(p) for p in result.recordings],
    }
    atomic_text(out / "report.json", json.dumps(rep, indent=1))
    atomic_text(out / "report.md", report_md(rep))
    return rep


def _rel(a, b):
    """(b - a) / a; None when a is 0 or missing."""
    if a is None or b is None or a == 0:
        return None
    return round((b - a) / a, 4)


def _report(cfg: Config, result: CoTraining, out: Path) -> dict:
    before, after = result.before, result.after
    hb, ha = before["heldout"]["at_fault"]["rate"], after["heldout"]["at_fault"]["rate"]
    nb, na = before["normal"]["collision"]["rate"], after["normal"]["collision"]["rate"]
    sb, sa = before["normal"]["mean_speed"], after["normal"]["mean_speed"]
    criteria = {
        "heldout_at_fault_reduction_ge_20pct": bool(
            hb and ha is not None and ha <= hb * (1 - TARGET_REDUCTION)
        ),
        "normal_collision_within_10pct": bool(na <= nb * (1 + NORMAL_TOLERANCE) + 1e-12),
        "normal_speed_within_10pct": bool(abs(sa - sb) <= NORMAL_TOLERANCE * sb),
    }
    criteria["all"] = all(criteria.values())
    return {
        "format": REPORT_FORMAT,
        "version": REPORT_VERSION,
        "output": str(out),
        "rounds": cfg.rounds,
        "resumed_from_round": result.start or None,
        "editor_iterations_per_round": cfg.editor_iterations,
        "planner_iterations_per_round": cfg.planner_iterations,
        "base_share": cfg.base_share,
        "traffic_heldout": cfg.env.traffic_mode.value,
        "before": before,
        "after": after,
        "relative_change": {
            "heldout_at_fault": _rel(hb, ha),
            "normal_collision": _rel(nb, na),
            "normal_mean_speed": _rel(sb, sa),
        },
        "criteria": criteria,
        "seconds": result.times,
        "history": result.history,
    }


def _fmt(x) -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.3f}"


def _ci(r: dict) -> str:
    lo, hi = r["ci95"] or (None, None)
    return f"{_fmt(r['rate'])} [{_fmt(lo)}, {_fmt(hi)}] ({r['k']}/{r['n']})"


def report_md(rep: dict) -> str:
    b, a, rc = rep["before"], rep["after"], rep["relative_change"]

    def pct(x):
        return "-" if x is None else f"{100 * x:+.1f} %"

    def row(label: str, part: str, key: str, change: str | None = None) -> tuple:
        return label, _ci(b[part][key]), _ci(a[part][key]), pct(rc[change]) if change else ""

    speed = tuple(f"{m['normal']['mean_speed']:.2f}" for m in (b, a))
    rows = [
        row("held-out suite, at-fault rate", "heldout", "at_fault", "heldout_at_fault"),
        row("held-out suite, collision rate", "heldout", "collision"),
        row("normal traffic, collision rate", "normal", "collision", "normal_collision"),
        row("normal traffic, at-fault rate", "normal", "at_fault"),
        ("normal traffic, mean speed [m/s]", *speed, pct(rc["normal_mean_speed"])),
    ]
    lines = [
        f"# marl-edit cotrain: {rep['rounds']} rounds "
        f"({rep['editor_iterations_per_round']} editor + {rep['planner_iterations_per_round']} "
        f"planner PPO iterations each, base share {rep['base_share']})",
        "",
        "| measure | before | after | change |",
        "|---|---|---|---|",
        *(f"| {m} | {x} | {y} | {c} |" for m, x, y, c in rows),
        "",
        "Rates with 95 % Wilson intervals. Criteria: "
        + ", ".join(f"{k} {'yes' if v else 'no'}" for k, v in rep["criteria"].items()),
        "",
        "Wall time [s]: " + ", ".join(f"{k} {v}" for k, v in rep["seconds"].items()),
    ]
    return "\n".join(lines) + "\n"


def report(rep: dict) -> str:
    """The report as text."""
    return (
        f"cotrain: {rep['rounds']} rounds in {rep['output']}\n"
        f"  before: {measures_line(rep['before'])}\n  after:  {measures_line(rep['after'])}\n"
        f"  criteria: {rep['criteria']}\n  seconds: {rep['seconds']}"
    )
