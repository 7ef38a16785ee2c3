"""Stress-test a planner: an editor's episodes against the planner's unedited base rate, from
Python, without files.

    from marl_edit.evaluation import stress_test
    result = stress_test(MyPlanner(), "highway", episodes=64, seed=0)
    print(result.stressed.at_fault, "vs base", result.base.at_fault)

1. **Base rate.** The planner drives every base scenario of the editor's pool (or of
   ``scenarios``) closed loop, unedited, in the env's traffic mode (``sim.rollout``, batched).
2. **Stressed.** The editor (a checkpoint, ``default`` = the shipped one, or ``random``: the
   uniform-random baseline in the shipped editor's env) runs ``episodes`` editing episodes (cut
   to what ``budget`` leaves) in chunks of ``num_envs``, each chunk a batched ``EditorVecEnv``
   of one episode per row seeded by (seed, chunk) alone
   (:func:`~marl_edit.search.episodes.run_chunk`), so a chunk's episodes are the same
   wherever it runs: here, in ``workers`` local processes or as Ray tasks; the merged result
   equals a one-process run's. One planner rollout per episode. The planner drives each final
   scene.
3. **Result** (:class:`StressResult`): stressed and base rates with 95 % Wilson intervals,
   contact types, the failures' breakdown (:func:`~marl_edit.evaluation.measure.failure_breakdown`),
   the solvable share, time to collision, realism, edits chosen / accepted per operation,
   invalid episodes, clipped actions (``DriveRates``: the steps whose continuous action was
   clipped to the vehicle bounds, :func:`marl_edit.sim.bicycle.clip_action`), planner
   rollouts, the worst scenarios, and every episode's row and final scenario. ``on_episode``
   sees each episode as it arrives (the ``marl-edit stress`` job writes the failing ones into
   a suite there).

``planner``: a spec string (``idm``, ``ppo``, ``module:Class``, ``file.py:Class``) or a planner
object (:func:`marl_edit.planners.resolve`: a plug-in object's failures are flagged per drive,
never fatal); ``scenarios``: a pool spec (``highway``, ``commonroad:PATH``, ...) or None (the
editor's own pool). Objects run in this process only (``workers`` 1, no Ray).
"""

from __future__ import annotations

import contextlib
import dataclasses
import sys
import time
from collections.abc import Callable
from pathlib import Path

from marl_edit.config import ConfigError
from marl_edit.evaluation.executors import Cluster, on_processes, on_ray, ray_module
from marl_edit.evaluation.stats import DriveRates, median, share
from marl_edit.record.policy import RecordingPolicy
from marl_edit.sim import compiled

RANDOM = "random"
"""``editor`` value: a uniform-random editor (the baseline at the same rollout budget)."""
LOCAL_THREADS = 1
"""torch intra-op threads of the phases run in this process when ``threads`` is 0. The
batches are small (``num_envs`` rows, tensors of a few thousand elements): extra threads only
wake and spin. The default stress (128 episodes) on a 2-core machine shared with other jobs:
67-75 s wall with torch's 2 threads, 21-22 s with 1, the same report; on the same machine idle,
12.2 s (cf69010, 2 threads) against 10.9 s (2026-12-24, ``tools/bench_sim_step.py``)."""
FORMAT = "marl-edit stress report"
VERSION = 2
"""Of :meth:`StressResult.to_json` (version 1: the report before it had a header)."""


@dataclasses.dataclass(frozen=True)
class StressResult:
    """What a stress test found (module docstring). ``episode_rows``: one plain dict per
    episode, in episode order; ``finals``: their final scenarios (one batch, CPU) or None."""

    interrupted: bool
    planner: str
    editor: str
    """``trained`` or ``random``."""
    checkpoint: str
    trained_iterations: int | None
    finetune: dict | None
    pool: str
    pool_size: int
    traffic: str
    greedy: bool
    seed: int
    episodes_requested: int
    episodes_planned: int
    stressed: DriveRates
    base: DriveRates
    base_drawn: DriveRates
    """The base rate over the bases the episodes drew."""
    new_failures: int
    contacts: dict
    failures: dict
    solvable_share: float | None
    time_to_collision_s: dict
    mean_n_safe_before: float | None
    mean_n_safe_after: float | None
    mean_edits: float | None
    realism: dict
    operations: dict
    planner_rollouts: dict
    worst: tuple[dict, ...]
    episode_rows: tuple[dict, ...]
    scale_out: dict
    seconds: dict
    finals: object = dataclasses.field(default=None, repr=False, compare=False)

    @property
    def episodes(self) -> int:
        return len(self.episode_rows)

    @property
    def invalid_episodes(self) -> int:
        return sum(e["invalid"] for e in self.episode_rows)

    @property
    def failing(self) -> tuple[dict, ...]:
        """The failing episodes' rows (a collision on a valid drive)."""
        return tuple(e for e in self.episode_rows if e["collided"] and not e["invalid"])

    def to_json(self) -> dict:
        """The result as plain data (``report.json`` of ``marl-edit stress`` adds its files)."""
        fails = self.failing
        return {
            "format": FORMAT,
            "version": VERSION,
            "interrupted": self.interrupted,
            "planner": self.planner,
            "editor": self.editor,
            "checkpoint": self.checkpoint,
            "trained_iterations": self.trained_iterations,
            "finetune": self.finetune,
            "pool": self.pool,
            "pool_size": self.pool_size,
            "traffic": self.traffic,
            "greedy": self.greedy,
            "seed": self.seed,
            "episodes_requested": self.episodes_requested,
            "episodes_planned": self.episodes_planned,
            "episodes": self.episodes,
            "invalid_episodes": self.invalid_episodes,
            "stressed": self.stressed.to_json(),
            "base": self.base.to_json(),
            "base_drawn": self.base_drawn.to_json(),
            "new_failures": self.new_failures,
            "contacts": self.contacts,
            "failures": self.failures,
            "solvable_share": self.solvable_share,
            "time_to_collision_s": self.time_to_collision_s,
            "mean_n_safe_before": self.mean_n_safe_before,
            "mean_n_safe_after": self.mean_n_safe_after,
            "mean_edits": self.mean_edits,
            "realism": self.realism,
            "operations": self.operations,
            "planner_rollouts": self.planner_rollouts,
            "worst": list(self.worst),
            "suite_scenarios": len(fails),
            "recordings": [e["recording"] for e in self.episode_rows if e["recording"]],
            "episode_rows": list(self.episode_rows),
            "scale_out": self.scale_out,
            "seconds": self.seconds,
        }


@dataclasses.dataclass(frozen=True)
class StressEpisode:
    """One stressed episode as it arrives (what ``on_episode`` gets): plain data, the same
    wherever its chunk ran."""

    row: dict
    """Its report row (outcome, n_safe, edits, what was hit, ``suite`` / ``recording`` None)."""
    ops: list[tuple[str, bool]]
    """(operation, accepted) of each edit."""
    final: object
    """Its final scenario (one row, CPU)."""
    log_json: str
    """Its edit log (:meth:`~marl_edit.edits.log.EditLog.to_json`)."""
    suite_entry: dict | None
    """A failing episode's ``scenario.json`` entry
    (:func:`marl_edit.suite.entry`; its ``recording`` None until written),
    else None."""
    recording: tuple[str, bytes] | None
    """(file name, bytes) of its ``.rrd`` recording, if the recording policy kept it."""

    @property
    def failing(self) -> bool:
        return self.suite_entry is not None


def stress_test(
    planner,
    scenarios: str | None = None,
    *,
    on_episode: Callable[[StressEpisode], dict | None] | None = None,
    progress: bool = False,
    **options,
) -> StressResult:
    """Stress-test ``planner`` on ``scenarios`` (module docstring); returns the
    :class:`StressResult`. ``options``: those of :class:`StressRun` (``editor``, ``episodes``,
    ``seed``, ``num_envs``, ``budget``, ``workers``, ``ray``, ``record``, ...);
    ``on_episode(episode)`` sees each :class:`StressEpisode` as it arrives and may return
    updates of its row (e.g. where it wrote the episode's ``suite`` folder and ``recording``);
    ``progress``: a progress bar on stderr."""
    run = StressRun(planner, scenarios, **options)
    with run.cluster():
        run.drive_bases()
        run.run_stressed(on_episode, progress=progress)
    return run.result()


class StressRun:
    """A stress test in phases (:func:`stress_test` runs them all): :meth:`drive_bases`,
    :meth:`run_stressed`, and :meth:`result` of whatever has been gathered (a run
    interrupted part way gives the result of the episodes done).

    ``editor``: an editor checkpoint (``marl-edit train``), ``default`` (the shipped one) or
    ``random``; ``episodes`` stressed episodes (cut to what ``budget`` planner rollouts leave,
    the base drives counted) in chunks of ``num_envs``, on ``workers`` local processes or Ray
    (``ray``: ``local`` or a cluster address); ``pool_size`` / ``pool_seed``: the pool's (None:
    the editor's); ``greedy``: the policy's mode; ``threads``: torch threads (0: automatic:
    :data:`LOCAL_THREADS` while this process drives, edits and measures, torch's count
    restored after each phase; a worker's share of torch's count);
    ``record``: which episodes are recorded (default none; the bytes reach ``on_episode``);
    ``worst``: the worst scenarios listed."""

    def __init__(
        self,
        planner,
        scenarios: str | None = None,
        *,
        editor: str = "default",
        episodes: int = 128,
        seed: int = 0,
        pool_size: int | None = None,
        pool_seed: int | None = None,
        greedy: bool = False,
        num_envs: int = 32,
        budget: int | None = None,
        workers: int = 1,
        ray: str | None = None,
        threads: int = 0,
        device: str = "cpu",
        record: RecordingPolicy | None = None,
        worst: int = 5,
    ):
        from marl_edit.search.editors import editor_env

        self.t0 = time.perf_counter()
        self.episodes_requested, self.seed, self.greedy = episodes, seed, greedy
        self.scenarios, self.pool_size, self.pool_seed = scenarios, pool_size, pool_seed
        self.num_envs, self.budget, self.workers, self.ray = num_envs, budget, workers, ray
        self.threads, self.device, self.worst = threads, device, worst
        self.record = record if record is not None else RecordingPolicy()
        self.random = editor == RANDOM
        self.editor_spec = "default" if self.random else editor
        """The checkpoint asked for (``default`` for the random editor: its env config)."""
        self.checkpoint = self.editor_spec
        """The checkpoint whose env config (and, unless random, actor) the episodes use: the
        one asked for, or its fine-tuned copy."""
        self.ray_module = ray_module(ray)  # a missing extra fails before anything runs
        if not isinstance(planner, str) and (workers > 1 or ray is not None):
            raise ConfigError(
                "planner: a planner object runs in this process only; give a spec string "
                "(module:Class or file.py:Class) to run on several workers or Ray"
            )
        if threads:
            import torch

            torch.set_num_threads(threads)
        if not isinstance(planner, str):
            from marl_edit.planners import resolve

            planner, _ = resolve(planner, device)  # a plug-in object behind the checks, once
        # the probe: the pool, its traffic and the planner as the chunks will see them
        with self.local_threads():
            self.env, _, self.ck, self.spec = editor_env(
                self.checkpoint,
                scenarios=scenarios,
                num_envs=1,
                seed=seed,
                device=device,
                planner=planner,
                pool_size=pool_size,
                pool_seed=pool_seed,
            )
        self.planner = planner if not isinstance(planner, str) else None
        """The planner object every chunk shares (None: each builds one from the spec)."""
        self.base: list[dict] = []
        self.rows: dict[int, dict] = {}
        self.finals: dict[int, object] = {}
        from marl_edit.edits.base import Op

        self.ops: dict[str, list[int]] = {o.name.lower(): [0, 0] for o in Op}
        self.planned = 0
        self.interrupted = False
        self.finetune: dict | None = None
        self.seconds = {"base": 0.0, "finetune": 0.0, "stressed": 0.0}
        self.rollouts = {"base": 0, "finetune": 0, "stressed": 0}

    # ------------------------------------------------------------------------- phases
    def cluster(self):
        """A context in which the run's Ray cluster (if any) is up."""
        return Cluster(self.ray_module, self.ray, self.workers)

    def local_threads(self):
        """A context in which torch uses :data:`LOCAL_THREADS` intra-op threads (``threads``
        0; a given count was set once, for the whole process)."""
        return torch_threads(0 if self.threads else LOCAL_THREADS)

    def drive_bases(self) -> None:
        """The planner's unedited drive of every base scenario of the pool."""
        from marl_edit.evaluation.measure import base_drives
        from marl_edit.planners import resolve

        t = time.perf_counter()
        planner = self.planner if self.planner is not None else resolve(self.spec, self.device)[0]
        with self.local_threads():
            self.base = base_drives(self.env.core.pool, planner, self.env.core.traffic)
        self.rollouts["base"] = len(self.base)
        self.seconds["base"] = round(time.perf_counter() - t, 2)

    def finetuned(self, checkpoint: str, info: dict, rollouts: int, seconds: float) -> None:
        """The episodes use ``checkpoint``, fine-tuned on this planner with ``rollouts``
        planner rollouts (``info``: what the result says of it)."""
        if self.random:
            raise ConfigError("finetune: the random editor has no weights to fine-tune")
        self.checkpoint, self.finetune = checkpoint, info
        self.rollouts["finetune"], self.seconds["finetune"] = int(rollouts), round(seconds, 2)

    def stressed_episodes(self) -> int:
        """The episodes to run: ``episodes``, cut to what ``budget`` leaves."""
        if self.budget is None:
            return self.episodes_requested
        left = self.budget - self.rollouts["base"] - self.rollouts["finetune"]
        if left < 1:
            raise ConfigError(
                f"budget: {self.budget} planner rollouts leave none for stressed episodes "
                f"(base {self.rollouts['base']}, finetune {self.rollouts['finetune']})"
            )
        return min(self.episodes_requested, left)

    def tasks(self) -> list[dict]:
        """The chunks (plain data, but the shared planner and pool in this process)."""
        from marl_edit.search.editors import checkpoint_path
        from marl_edit.search.episodes import chunk_seed, plan_chunks

        on_ray = self.ray_module is not None
        path = str(checkpoint_path(self.checkpoint))
        blob = Path(path).read_bytes() if on_ray else None  # other nodes: no shared disk
        remote = on_ray or self.workers > 1
        threads = self.threads or max(1, _threads() // max(1, self.workers))
        common = {
            "scenarios": self.scenarios,
            "pool_size": self.pool_size,
            "pool_seed": self.pool_seed,
            "device": self.device,
            "greedy": self.greedy,
            "record": self.record,
            "checkpoint": path,
            "checkpoint_bytes": blob,
            "random": self.random,
            "planner": self.spec if self.planner is None else self.planner,
            "pool": None if remote else self.env.core.pool,
            "threads": threads if remote else 0,
        }
        return [
            {**common, "chunk": j, "start": s, "n": n, "seed": chunk_seed(self.seed, j)}
            for j, s, n in plan_chunks(self.planned, self.num_envs)
        ]

    def run_stressed(self, on_episode=None, progress: bool = False) -> None:
        """Run the stressed episodes, handing each to ``on_episode`` as it arrives."""
        from tqdm import tqdm

        self.planned = self.stressed_episodes()
        tasks = self.tasks()
        t = time.perf_counter()
        bar = tqdm(
            total=self.planned, desc="stress", unit="ep", file=sys.stderr, disable=not progress
        )
        here = self.ray_module is None and self.workers == 1
        try:
            with self.local_threads() if here else contextlib.nullcontext():
                if self.ray_module is not None:
                    events = on_ray(self.ray_module, _chunk_events, tasks)
                elif self.workers > 1:
                    events = on_processes(self.workers, _chunk_events, tasks)
                else:
                    events = (e for task in tasks for e in iter_chunk(task))
                for kind, value in events:
                    if kind == "rollouts":
                        self.rollouts["stressed"] += int(value)
                    else:
                        self._consume(value, on_episode)
                        bar.update(1)
                    self.seconds["stressed"] = round(time.perf_counter() - t, 2)
        finally:
            bar.close()
            self.seconds["stressed"] = round(time.perf_counter() - t, 2)

    def _consume(self, ep: StressEpisode, on_episode) -> None:
        row = ep.row
        row["base_collided"] = self.base[row["base_index"]]["collided"] if self.base else None
        for name, accepted in ep.ops:
            counts = self.ops.setdefault(name, [0, 0])
            counts[0] += 1
            counts[1] += bool(accepted)
        if on_episode is not None:
            row.update(on_episode(ep) or {})
        self.finals[row["episode"]] = ep.final
        self.rows[row["episode"]] = row

    # ------------------------------------------------------------------------- result
    def result(self) -> StressResult:
        with self.local_threads():
            return self._result()

    def _result(self) -> StressResult:
        from marl_edit.evaluation.measure import contacts, failure_breakdown, realism
        from marl_edit.scenario import Scenario
        from marl_edit.search.editors import checkpoint_path
        from marl_edit.search.episodes import plan_chunks

        eps = [self.rows[i] for i in sorted(self.rows)]
        fails = [e for e in eps if e["collided"] and not e["invalid"]]
        ttc = sorted(e["time_to_collision_s"] for e in fails)
        worst = sorted(
            fails,
            key=lambda e: (
                not e["at_fault"],
                e["first_collision"],
                e["n_safe_after"],
                e["episode"],
            ),
        )[: self.worst]
        drawn = [self.base[e["base_index"]] for e in eps] if self.base else []
        finals = Scenario.stack([self.finals[i] for i in sorted(self.finals)]) if eps else None
        pool = self.env.core.pool
        return StressResult(
            interrupted=self.interrupted,
            planner=self.spec,
            editor=RANDOM if self.random else "trained",
            checkpoint=str(checkpoint_path(self.editor_spec)),
            trained_iterations=None if self.random else self.ck["iteration"],
            finetune=self.finetune,
            pool=str(self.env.cfg.pool_spec),
            pool_size=pool.size,
            traffic=self.env.core.traffic.value,
            greedy=self.greedy,
            seed=self.seed,
            episodes_requested=self.episodes_requested,
            episodes_planned=self.planned,
            stressed=DriveRates.of(eps),
            base=DriveRates.of(self.base),
            base_drawn=DriveRates.of(drawn),
            new_failures=sum(not e["base_collided"] for e in fails if self.base),
            contacts={"stressed": contacts(eps), "base": contacts(self.base)},
            failures=failure_breakdown(eps),
            solvable_share=share(sum(e["n_safe_after"] > 0 for e in fails), len(fails)),
            time_to_collision_s={
                "mean": round(sum(ttc) / len(ttc), 6) if ttc else None,
                "median": round(median(ttc), 6) if ttc else None,
            },
            mean_n_safe_before=share(sum(e["n_safe_before"] for e in eps), len(eps)),
            mean_n_safe_after=share(sum(max(e["n_safe_after"], 0) for e in eps), len(eps)),
            mean_edits=share(sum(e["edits"] for e in eps), len(eps)),
            realism=realism(pool.scenarios, finals, self.env.core.cfg.edits.undrivable),
            operations={k: {"chosen": c, "accepted": a} for k, (c, a) in self.ops.items()},
            planner_rollouts={
                **self.rollouts,
                "total": sum(self.rollouts.values()),
                "budget": self.budget,
            },
            worst=tuple(_worst_row(e) for e in worst),
            episode_rows=tuple(eps),
            scale_out={
                "workers": self.workers,
                "ray": self.ray,
                "chunks": len(plan_chunks(self.planned, self.num_envs)) if self.planned else 0,
            },
            seconds={
                **self.seconds,
                "compile": compiled.STATS.as_dict()["seconds"],  # this process's, within total
                "total": round(time.perf_counter() - self.t0, 2),
            },
            finals=finals,
        )


def _worst_row(e: dict) -> dict:
    keys = ("episode", "base_id", "at_fault", "contact", "hit_kind", "first_collision")
    keys += ("collided_with", "time_to_collision_s", "n_safe_before", "n_safe_after", "edits")
    keys += ("suite", "recording")
    return {k: e[k] for k in keys}


# ----------------------------------------------------------------------------- chunks
def _threads() -> int:
    import torch

    return torch.get_num_threads()


@contextlib.contextmanager
def torch_threads(n: int):
    """torch's intra-op thread count set to ``n`` inside (0: left as it is), restored after."""
    import torch

    old = torch.get_num_threads()
    if not n or n == old:
        yield
        return
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(old)


def iter_chunk(task: dict):
    """Run one chunk: ``task["n"]`` editing episodes, one per env row, seeded by the chunk's
    seed alone (:func:`~marl_edit.search.episodes.run_chunk`). Yields ("rollouts", k) per
    env step (the planner drives of the step) and ("episode", :class:`StressEpisode`) per
    finished episode. Nothing is written outside a temporary folder: the caller keeps what it
    wants."""
    import tempfile

    import torch

    from marl_edit.edits.action import NUM_PARAMS
    from marl_edit.search.editors import actor_editor, editor_env, random_editor
    from marl_edit.search.episodes import run_chunk

    n, start = task["n"], task["start"]
    if task["threads"]:
        torch.set_num_threads(task["threads"])
    with tempfile.TemporaryDirectory(prefix="marl-edit-stress-") as tmp:
        tmp = Path(tmp)
        ckpt = task["checkpoint"]
        if task["checkpoint_bytes"] is not None:
            ckpt = str(tmp / "editor.pt")
            Path(ckpt).write_bytes(task["checkpoint_bytes"])
        env, actor, _, spec = editor_env(
            ckpt,
            scenarios=task["scenarios"],
            num_envs=n,
            seed=task["seed"],
            device=task["device"],
            planner=task["planner"],
            record=task["record"],
            record_dir=tmp / "recordings",
            pool_size=task["pool_size"],
            pool_seed=task["pool_seed"],
            pool=task["pool"],
        )
        env.episodes_finished = start
        if task["random"]:
            editor = random_editor(NUM_PARAMS)
        else:
            editor = actor_editor(actor, task["greedy"])
        g = torch.Generator().manual_seed(task["seed"])
        steps: list[int] = []

        def count(res) -> None:
            steps.append(res.finished.numel() if res.final_rollout is not None else 0)

        for ep in run_chunk(env, editor, g, start=start, on_step=count):
            while steps:
                yield ("rollouts", steps.pop(0))
            yield ("episode", _episode(task, env, ep, spec))
        while steps:
            yield ("rollouts", steps.pop(0))


def _episode(task: dict, env, ep, spec: str) -> StressEpisode:
    """A finished episode as plain data (:class:`StressEpisode`)."""
    from marl_edit import suite
    from marl_edit.evaluation.measure import drive_row, hit_object, ops_accepted
    from marl_edit.search.episodes import edit_ops

    res, b, k, i = ep.result, ep.row, ep.k, ep.index
    log = ep.log
    final = ep.final()
    drive = res.final_rollout
    row = {"episode": i, "base_id": log.base_id, "base_index": int(res.base_index[b])}
    if drive is not None:
        row.update(drive_row(drive, k, final.dt))
    else:  # use_collision off: no drive
        row.update(collided=False, at_fault=False, invalid=False, first_collision=-1)
        row.update(collided_with=0, contact="none", time_to_collision_s=None, clipped_actions=0)
    rec_file = env.last_recordings.get(b)
    row.update(
        n_safe_before=int(res.n_safe_base[b]),
        n_safe_after=int(res.n_safe[b]),
        edits=len(log.records),
        accepted_edits=sum(bool(r.accepted) for r in log.records),
        base_collided=None,
        suite=None,
        recording=None,
    )
    ops = edit_ops(log)
    row["ops_accepted"] = ops_accepted(ops)
    base = env.core.pool.scenarios.index([row["base_index"]]).to("cpu")
    row.update(hit_object(row, base, final, log))
    entry = None
    if row["collided"] and not row["invalid"]:
        entry = suite.entry(
            env,
            res,
            b,
            k,
            planner=spec,
            checkpoint=RANDOM if task["random"] else task["checkpoint"],
            greedy=task["greedy"],
            ret=ep.ret,
            recording=None,
        )
        entry.update(episode=i, contact=row["contact"])
    recording = (rec_file.name, rec_file.read_bytes()) if rec_file is not None else None
    return StressEpisode(row, ops, final, log.to_json(), entry, recording)


def _chunk_events(task: dict) -> list:
    """All events of one chunk (what a worker process or a Ray task returns)."""
    return list(iter_chunk(task))
