"""``marl-edit stress``: stress-test a planner with a trained editor against its unedited base rate.

    marl-edit stress [--planner SPEC] [--scenarios POOL] [--episodes N] [--budget ROLLOUTS]
                     [--finetune ITERS] [--seed S] [--out DIR] [--workers N] [--ray local|ADDRESS]

1. **Base rate.** The planner drives every base scenario of the editor's pool (or of
   ``--scenarios``) closed loop, unedited, in the env's traffic mode (``sim.rollout``, batched):
   collision and at-fault rates with 95 % Wilson intervals, invalid drives (the planner failed,
   :class:`~marl_edit.planners.CheckedPlanner`) counted apart.
2. **Fine-tuning** (``finetune`` > 0): PPO from the editor's weights against this planner on this
   pool (``marl-edit train`` with ``init``, into ``DIR/finetune/``); its planner rollouts count.
3. **Stressed.** The editor of ``checkpoint`` (``default`` = the shipped one, ``random`` = the
   uniform-random baseline) runs ``episodes`` editing episodes (cut to what ``budget`` leaves) in
   chunks of ``num_envs``: a batched ``EditorVecEnv`` of one episode per row, seeded by
   (seed, chunk) alone (:func:`chunk_seed`), so a chunk's episodes are the same wherever it runs:
   here, in ``workers`` local processes or as Ray tasks; the merged report equals a one-process
   run's. One planner rollout per episode: a row whose episode is done idles (refused edits) and
   is never driven again. The planner drives each final scene. Every *failing* episode (a collision on a valid drive) is written to
   ``DIR/suite/<NNNN>_<base id>/`` (NNNN = the episode number, as in its recording's name) in
   ``marl-edit generate``'s format, so ``marl-edit replay DIR`` re-drives and checks them.
4. **Report.** ``DIR/report.json`` and ``DIR/report.md``: at-fault and all-collision rates with
   95 % intervals, stressed and base (and the base rate over the bases the episodes drew);
   contact types; the failures' breakdown (``"failures"``, ``all`` and ``at_fault``: what the
   AV hit first, ``region`` / ``edited_car`` (a track the accepted edits changed or added, the
   final scenario against the episode's base) / ``unedited_car``, crossed with the contact type;
   the accepted edits per operation and the failures that used each; the distinct bases and the
   most failures from one: :func:`failure_breakdown`, from the episode rows' ``hit_kind``,
   ``hit_edited``, ``hit_ops`` and ``ops_accepted``, so chunks merge exactly); the solvable
   share of the collisions (some anchor still safe after the edits, n_safe > 0); time to
   collision ((first_collision + 1) * dt after t_now: the overlap is first seen at the end of
   step ``first_collision``); realism (speed / accel / jerk JSD of the final
   scenarios' other vehicles against the base scenarios', on edges fitted on the bases; rule
   violation rates, finals vs bases); edits chosen / accepted per operation; invalid episodes;
   wall time and planner rollouts used; the worst scenarios (at fault first, then the earliest
   collision, then the fewest safe anchors) with their suite folder and recording.
   ``DIR/summary.png``: the rates with their intervals, the edit histogram and the worst case's
   bird's-eye view (``DIR/worst.png``, the recording's PNG view when it was recorded).
5. Recordings (``DIR/recordings``) follow ``recording`` (default: the episodes with a collision).

Every draw is seeded by ``seed`` (the env's base draws and edit seeds, the policy's samples):
the same command gives the same report except the wall times (``seconds``). Ctrl-C writes the
report of the episodes done so far (``"interrupted": true``) and exits with code 130; the suite
holds only complete scenario folders (a chunk's files are written by this process only, as its
episodes arrive). ``--out`` (and ``recording.dir`` outside it) must be new, empty or a folder of
this job (:mod:`marl_edit.jobs.outputs`); one that holds a ``report.json``, a ``suite/`` or a
``finetune/`` is refused: nothing is overwritten. A run that fails before writing anything leaves
no folder behind.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from pathlib import Path

from marl_edit.config import ConfigError, to_dict
from marl_edit.config.fields import MAX_BATCH, MAX_EPISODES, MAX_POOL, check_int
from marl_edit.jobs import checks, outputs
from marl_edit.jobs.choices import RecordConfig, check_planner
from marl_edit.record.policy import RecordMode

RANDOM = "random"
"""``checkpoint`` value: a uniform-random editor (the baseline at the same rollout budget)."""


@dataclasses.dataclass(frozen=True)
class Config:
    """Stress-test a planner: the editor's failing scenarios and rates vs the unedited base."""

    planner: str = "idm"
    """Planner under test (idm | log | ppo | il | package.module:Class | path/to/file.py:Class)."""
    scenarios: str | None = None
    """Pool (highway | merge | intersection | commonroad:PATH); None = the editor's own."""
    pool_size: int | None = None
    """Base scenarios in the pool (the base rate's drives); None = the editor's (64)."""
    pool_seed: int | None = None
    """The pool's generation / window-draw seed; None = the editor's (its training pool:
    give another for held-out highway-env scenes)."""
    episodes: int = 128
    """Stressed editing episodes."""
    seed: int = 0
    """Base draws, edit seeds and the policy's samples."""
    out: str | None = None
    """Output folder (``report.json``, ``report.md``, ``summary.png``, ``suite/``,
    ``recordings/``); refused if it holds a report or a suite. None: a new
    ``recordings/stress/<YYYYmmdd-HHMMSS>/``."""
    checkpoint: str = "default"
    """An editor checkpoint (``marl-edit train``), ``default`` (the shipped editor) or ``random``
    (uniform-random edits in the shipped editor's env: the baseline)."""
    greedy: bool = False
    """The policy's mode instead of samples."""
    budget: int | None = None
    """Planner rollouts the whole run may use (base + fine-tuning + stressed episodes, one
    rollout each); the stressed episodes are cut to fit. None: ``episodes`` decides."""
    finetune: int = 0
    """PPO iterations fine-tuning the editor on this planner and pool first (``marl-edit
    train`` with ``init``; written to ``out/finetune``); 0: the editor as given."""
    finetune_envs: int = 32
    """Editing envs of the fine-tuning."""
    num_envs: int = 32
    """Episodes run at once: a chunk. Episode i belongs to chunk i // num_envs, whose draws are
    seeded by (seed, chunk) alone: the numbers depend on seed and num_envs, not on workers."""
    workers: int = 1
    """Local processes running the chunks (1: this process)."""
    ray: str | None = None
    """Run the chunks as Ray tasks: ``local`` starts a local cluster of ``workers`` CPUs, an
    address (``host:6379``, ``ray://host:10001``) joins a running one (``marl-edit[ray]``)."""
    threads: int = 0
    """torch CPU threads per process (0: automatic: one in this process while it drives, edits
    and measures (:data:`~marl_edit.evaluation.stress.LOCAL_THREADS`: the batches are small),
    a worker's share of torch's count)."""
    worst: int = 5
    """Worst scenarios listed in the report."""
    analyze: bool = True
    """Take every failing scenario apart at the end (``marl-edit analyze``, into
    ``out/analysis``): its failure mode, the party hit and the edits that made it, the edits it
    needs, its minimal sub-log, counterfactuals and clusters; the report leads with the mode
    table. About 8 batched planner rollouts per failure."""
    device: str = "cpu"
    quiet: bool = False
    recording: RecordConfig = RecordConfig(mode=RecordMode.COLLISIONS)
    """Which episodes are recorded; dir None = ``out/recordings``."""

    def __post_init__(self):
        check_int("episodes", self.episodes, 1, high=MAX_EPISODES)
        check_planner("planner", self.planner)
        check_int("num_envs", self.num_envs, 1, high=MAX_BATCH)
        check_int("seed", self.seed, 0)
        check_int("worst", self.worst, 0)
        if self.pool_size is not None:
            check_int("pool_size", self.pool_size, 1, high=MAX_POOL)
        if self.pool_seed is not None:
            check_int("pool_seed", self.pool_seed, 0)
        check_int("finetune", self.finetune, 0)
        check_int("finetune_envs", self.finetune_envs, 1, high=MAX_BATCH)
        check_int("workers", self.workers, 1, high=1024)
        check_int("threads", self.threads, 0)
        if self.budget is not None:
            check_int("budget", self.budget, 1, high=10 * MAX_EPISODES)
        if self.ray is not None and not str(self.ray).strip():
            raise ConfigError("ray: give 'local' or a cluster address")
        if self.checkpoint == RANDOM and self.finetune:
            raise ConfigError("finetune: the random editor has no weights to fine-tune")
        if self.out is not None and not str(self.out).strip():
            raise ConfigError("out: give a folder")


# ----------------------------------------------------------------------------- the job
def run(cfg: Config) -> dict:
    """Base rate, optional fine-tuning, stressed episodes, suite and report (module docstring);
    returns the report. A KeyboardInterrupt writes the partial report, then propagates (the CLI
    exits 130)."""
    from marl_edit.env.recording import timestamp
    from marl_edit.record.policy import default_folder

    checks.require_device(cfg.device)
    where = (
        Path(cfg.out).expanduser() if cfg.out is not None else default_folder("stress", timestamp())
    )
    # a failed run leaves no half-made folder behind
    with outputs.claimed_with("out", where, "stress", record_dir=cfg.recording.dir) as claim:
        out = claim.path
        for name in ("report.json", "suite", "finetune"):
            if (out / name).exists():
                raise ConfigError(
                    f"out: {out / name} exists already; give a new folder (nothing is overwritten)"
                )
        return _run(cfg, out)


def _run(cfg: Config, out: Path) -> dict:
    """:func:`run` in its claimed folder ``out``."""
    from marl_edit.evaluation.stress import StressRun

    stress = StressRun(
        cfg.planner,
        cfg.scenarios,
        editor=cfg.checkpoint,
        episodes=cfg.episodes,
        seed=cfg.seed,
        pool_size=cfg.pool_size,
        pool_seed=cfg.pool_seed,
        greedy=cfg.greedy,
        num_envs=cfg.num_envs,
        budget=cfg.budget,
        workers=cfg.workers,
        ray=cfg.ray,
        threads=cfg.threads,
        device=cfg.device,
        record=cfg.recording.policy,
        worst=cfg.worst,
    )
    files = _Files(cfg, out)
    with stress.cluster():
        (out / "suite").mkdir(parents=True)
        try:
            stress.drive_bases()
            if cfg.finetune:
                _finetune(cfg, stress, files)
            stress.run_stressed(files.episode, progress=not cfg.quiet)
        except KeyboardInterrupt:
            stress.interrupted = True
            files.write(stress.result())
            raise
        result = stress.result()
        if cfg.analyze and any((out / "suite").iterdir()):
            files.write(result)  # the plain report first: the analysis adds to it
            return files.write(result, _analysis(cfg, out))
        return files.write(result)


def _analysis(cfg: Config, out: Path) -> dict:
    """The suite's analysis (``marl-edit analyze`` into ``out/analysis``), as the report
    holds it: the mode table, diversity, clusters with their representatives' stories and
    pictures, and the cost."""
    from marl_edit.analysis.story import story
    from marl_edit.jobs.analyze import write_analysis

    if not cfg.quiet:
        print(f"stress: analysing the failures of {out / 'suite'}", file=sys.stderr)
    t = time.perf_counter()
    s = write_analysis(out, out / "analysis", quiet=cfg.quiet)
    rows = {r["scenario"]: r for r in s["scenarios"]}
    clusters = [
        {
            **g,
            "story": story(rows[g["representative"]]),
            "picture": _rel(s["pictures"].get(g["representative"]), out),
        }
        for g in s["clusters"]
    ]
    return {
        "file": "analysis/analysis.json",
        "modes": s["modes"],
        "diversity": s["diversity"],
        "clusters": clusters,
        "refused": s["refused"],
        "cost": s["cost"] | {"seconds": round(time.perf_counter() - t, 2)},
    }


def _rel(path: str | None, out: Path) -> str | None:
    if path is None:
        return None
    try:
        return str(Path(path).resolve().relative_to(out.resolve()))
    except ValueError:
        return path


def _finetune(cfg: Config, stress, files: _Files) -> None:
    """PPO on this planner and pool from the editor's weights (``marl-edit train`` with
    ``init``, into ``out/finetune``); the episodes then use its ``editor.pt``."""
    from marl_edit.config import build as build_config
    from marl_edit.jobs import train
    from marl_edit.models.editor_weights import PolicyConfig
    from marl_edit.search.editors import checkpoint_path

    env_cfg = dataclasses.replace(
        stress.env.cfg, num_envs=cfg.finetune_envs, seed=cfg.seed, keep_logs=True
    )
    try:  # the checkpoint's policy: a bad value names the file
        policy = build_config(PolicyConfig, stress.ck["policy"], "policy")
    except ConfigError as e:
        raise ConfigError(f"{checkpoint_path(cfg.checkpoint)}: {e}") from None
    t = time.perf_counter()
    s = train.run(
        train.Config(
            iterations=cfg.finetune,
            planner=stress.spec,
            seed=cfg.seed,
            save_interval=cfg.finetune,
            output=str(files.out / "finetune"),
            init=str(checkpoint_path(cfg.checkpoint)),
            device=cfg.device,
            progress=not cfg.quiet,
            env=env_cfg,
            policy=policy,
        )
    )
    info = {
        "iterations": cfg.finetune,
        "editor": files.rel(s["editor"]),
        "tensorboard": files.rel(s["tensorboard"]),
        "first": s["first"],
        "last": s["last"],
    }
    rollouts = sum(h["episodes"] for h in s["history"])
    stress.finetuned(s["editor"], info, rollouts, time.perf_counter() - t)


class _Files:
    """What the job writes: each failing episode's suite folder and each kept recording as the
    episodes arrive (``out/suite``, the recording folder), then the report."""

    def __init__(self, cfg: Config, out: Path):
        rec = cfg.recording
        self.cfg, self.out = cfg, out
        self.record_dir = Path(rec.dir if rec.dir is not None else out / "recordings")

    def rel(self, path) -> str | None:
        """``path`` relative to the out folder where it lies there (deterministic names)."""
        if path is None:
            return None
        p = Path(path)
        try:
            return str(p.resolve().relative_to(self.out.resolve()))
        except ValueError:
            return str(p)

    def episode(self, ep) -> dict:
        """Write an arriving episode's recording and, if it failed, its suite folder; returns
        where (the row's ``recording`` and ``suite``)."""
        from marl_edit import suite
        from marl_edit.files import atomic_with

        where = {}
        rec_path = None
        if ep.recording is not None:
            name, data = ep.recording
            self.record_dir.mkdir(parents=True, exist_ok=True)
            rec_path = self.record_dir / name
            atomic_with(rec_path, lambda tmp: Path(tmp).write_bytes(data))
            where["recording"] = self.rel(rec_path)
        if ep.failing:
            name = suite.folder_name(ep.row["episode"], ep.row["base_id"])
            entry = {**ep.suite_entry, "recording": str(rec_path) if rec_path else None}
            suite.write(self.out / "suite", name, entry, ep.log_json, ep.final)
            where["suite"] = f"suite/{name}"
        return where

    def write(self, result, analysis: dict | None = None) -> dict:
        """``report.json``, ``report.md`` and ``summary.png`` of ``result`` (and the suite's
        ``analysis`` where given); returns the report (the result's JSON and the job's files,
        config and total wall time)."""
        from marl_edit.files import atomic_text
        from marl_edit.report import stress as report_

        s = result.to_json()
        s.update(suite="suite", out=str(self.out), config=to_dict(self.cfg))
        if analysis is not None:  # its wall time with the others (``seconds``)
            analysis = {**analysis, "cost": dict(analysis["cost"])}
            took = analysis["cost"].pop("seconds")
            s["analysis"] = analysis
            if isinstance(s.get("seconds"), dict):
                s["seconds"]["analysis"] = took
                s["seconds"]["total"] = round(s["seconds"].get("total", 0.0) + took, 2)
        try:
            s["summary_png"] = report_.summary_png(s, self.out)
        except Exception as e:  # noqa: BLE001 - a figure never costs the report
            s["summary_png"] = None
            s["summary_png_error"] = f"{type(e).__name__}: {e}"
        atomic_text(self.out / "report.json", json.dumps(s, indent=1) + "\n")
        atomic_text(self.out / "report.md", report_.markdown(s))
        return s


def report(s: dict) -> str:
    """The report as a few lines (``report.md`` holds the tables)."""
    from marl_edit.report.stress import report as text

    return text(s)
