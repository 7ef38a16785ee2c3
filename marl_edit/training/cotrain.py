"""Co-training: the editor and the ``ppo`` planner learn in turn (robustness training).

Round r = 0 .. ``rounds`` - 1 (:meth:`CoTrainer.train_round`):

1. **editor phase** (:meth:`CoTrainer.editor_phase`): ``editor_iterations`` rsl-rl PPO
   iterations of the editor (:class:`~marl_edit.env.EditorVecEnv`) against the current planner,
   frozen; every finished episode's final scenario (``env.last_result.final_scenario``) is kept;
2. **planner phase** (:meth:`CoTrainer.planner_phase`): those finals, mixed with base scenarios
   of the editor's pool (:func:`mixed_rows`), are added to the planner's
   :class:`~marl_edit.env.planner_vec_env.ScenarioBuffer` (a ring of ``buffer_capacity`` rows,
   started with the pool's base rows); then ``planner_iterations`` PPO iterations of the planner
   in :class:`~marl_edit.env.planner_vec_env.PlannerVecEnv` on draws of that buffer, editor
   frozen.

With ``normal_share`` > 0, that share of the planner's parallel drives runs its own
pretraining setting instead (highway-v0 reset states, reactive IDM/MOBIL traffic,
``normal_horizon`` steps: :class:`~marl_edit.env.mixed.MixedPlannerEnv`), so normal driving is
not forgotten: the buffer's replayed 5 s windows alone teach it to dodge the editor's obstacles
but, measured in reactive traffic, to collide far more.

The planner's env drives the buffer in the editor env's own traffic mode
(``env.traffic_mode``: REPLAY for highway-env pools) and horizon (the pool's logged window), so
the planner learns on exactly the drives the editor made it fail. Base rows come from the
editor's pool, not from highway-env reset states: the buffer needs the editor's padding (N, L,
P, S, R, T), which highway-env resets do not have.

One runner per learner lives across rounds (``runner.learn(K)`` continues the iteration count;
:class:`~marl_edit.training.ppo.QuietSaveRunner`: no pickled rsl-rl saves, the checkpoint is
ours). The editor's planner *is* the planner runner's actor (shared module, put in eval mode
for the editor phase). Both envs restart their episodes at each round with seeds that depend
only on the round index, so a resumed run continues exactly as an uninterrupted one.

What each step shows plugs in as hooks (:class:`~marl_edit.training.hooked_env.HookedVecEnv`):
``editor_hooks`` see each editor step's :class:`~marl_edit.env.core.StepResult`,
``planner_hooks`` each planner step's (rewards, dones, extras); the trainer's own bookkeeping
(the finals, the editor's collision rates, the drive statistics) is the first hook of each.

The planner is measured (:mod:`marl_edit.evaluation.drives`) before and after on the held-out
adversarial suite (final scenarios of the *initial* editor against the *initial* planner, on
base scenes of another pool seed, episode seed outside the rounds') and in normal traffic.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import time
from collections.abc import Callable
from pathlib import Path

import torch

from marl_edit import checkpoint
from marl_edit.config import ConfigError, to_dict
from marl_edit.env import EditorVecEnv, StepResult
from marl_edit.env.mixed import MixedPlannerEnv
from marl_edit.env.planner_vec_env import PlannerEnvConfig, PlannerVecEnv, ScenarioBuffer
from marl_edit.env.pool import load_pool
from marl_edit.evaluation.drives import drive_normal, drive_suite, heldout_suite, normal_suite
from marl_edit.files import check_state_dict
from marl_edit.models import editor_weights
from marl_edit.planners import ppo
from marl_edit.scenario import Scenario
from marl_edit.scenario import io as scenario_io
from marl_edit.sim.planner import ActionKind
from marl_edit.training.editor import editor_train_cfg, init_checkpoint, load_init
from marl_edit.training.hooked_env import HookedVecEnv, StepHook
from marl_edit.training.planner import (
    HIGHWAY_POOL_SEED,
    DriveStats,
    highway_planner_env,
    planner_train_cfg,
)
from marl_edit.training.ppo import QuietSaveRunner

NAME = "cotrain"
"""The checkpoint's name (``checkpoint-cotrain.pt``)."""
SUITE_FILE = "heldout_suite.scn.safetensors"
NORMAL_FILE = "normal_suite.scn.safetensors"

EditorHook = Callable[[StepResult], None]
"""``hook(result)``: called after each editor step with the core's ``StepResult``."""


def mixed_rows(finals: list[Scenario], base: Scenario, base_share: float, generator):
    """The rows a round adds to the planner's buffer: every final scenario plus
    round(K * s / (1 - s)) base rows drawn uniformly (K finals, s = ``base_share``), shuffled
    together (``generator``, CPU). None without finals."""
    if not finals:
        return None
    f = Scenario.stack(finals)
    k = f.batch_size
    m = int(round(k * base_share / (1.0 - base_share)))
    parts = [f]
    if m:
        pick = torch.randint(0, base.batch_size, (m,), generator=generator)
        parts.append(base.index(pick).replace(scenario_id=()))
    rows = Scenario.stack(parts) if len(parts) > 1 else f
    order = torch.randperm(rows.batch_size, generator=generator)
    return rows.index(order).replace(scenario_id=())


def buffer_state(buffer: ScenarioBuffer) -> dict:
    """The buffer as plain data (CPU tensors and ints), for a checkpoint."""
    return {
        "tensors": {k: v.detach().cpu().clone() for k, v in buffer.scenarios.tensors().items()},
        "size": int(buffer.size),
        "cursor": int(buffer.cursor),
        "added": int(buffer.added),
    }


def restore_buffer(buffer: ScenarioBuffer, state: dict) -> None:
    """The inverse of :func:`buffer_state`, in place."""
    for k, v in buffer.scenarios.tensors().items():
        v.copy_(state["tensors"][k].to(v.device))
    buffer.size, buffer.cursor, buffer.added = state["size"], state["cursor"], state["added"]


def check_resume_extra(extra: dict, path: Path) -> None:
    """The ``extra`` of a co-training checkpoint (:meth:`CoTrainer.save_round`) has every field,
    each of its type, its numbers finite; else a :class:`~marl_edit.checkpoint.CheckpointError`
    naming ``path`` and the field (the buffer's tensors are checked against the buffer when
    restored)."""

    def bad(field: str, what: str):
        return checkpoint.CheckpointError(f"{path}: field 'extra.{field}' {what}")

    def number(field: str, v, low: float) -> None:
        ok = isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
        if not ok or v < low:
            raise bad(field, f"is {v!r}, expected a finite number >= {low}")

    for key, tp in (
        ("planner_optimizer", dict),
        ("learning_rate", dict),
        ("iteration", dict),
        ("buffer", dict),
        ("history", list),
        ("before", dict),
        ("times", dict),
    ):
        if not isinstance(extra.get(key), tp):
            raise bad(key, f"is missing or not a {tp.__name__}")
    for who in ("editor", "planner"):
        number(f"learning_rate.{who}", extra["learning_rate"].get(who), 0.0)
        it = extra["iteration"].get(who)
        if not isinstance(it, int) or isinstance(it, bool) or not 0 <= it <= checkpoint.MAX_EPOCH:
            raise bad(
                f"iteration.{who}", f"is {it!r}, expected an int in [0, {checkpoint.MAX_EPOCH}]"
            )
    buf = extra["buffer"]
    if not isinstance(buf.get("tensors"), dict):
        raise bad("buffer.tensors", "is missing or not a mapping")
    for key in ("size", "cursor", "added"):
        v = buf.get(key)
        if not isinstance(v, int) or isinstance(v, bool) or v < 0:
            raise bad(f"buffer.{key}", f"is {v!r}, expected an int >= 0")
    for key, v in extra["times"].items():
        number(f"times.{key}", v, 0.0)
    try:
        measures_line(extra["before"])
    except (KeyError, TypeError, ValueError) as e:
        raise bad("before", f"is not a measurement ({type(e).__name__}: {e})") from None


def planner_weights(spec: str) -> tuple[Path, dict]:
    """(file, weights) of the planner to co-train: ``ppo`` (the shipped one) or a file."""
    path = ppo.SHIPPED if spec == "ppo" else Path(spec).expanduser()
    try:
        return path, ppo.load_weights(path)
    except ppo.PlannerWeightsError as e:
        raise ConfigError(f"planner: {e}") from None


@dataclasses.dataclass(frozen=True)
class CoTraining:
    """What :meth:`CoTrainer.train` did."""

    before: dict
    """The initial planner's measures: ``heldout`` and ``normal`` (:mod:`~.evaluation.drives`)."""
    after: dict
    """The co-trained planner's."""
    history: list[dict]
    """One row per round (every round, those of earlier runs too)."""
    times: dict[str, float]
    """Wall time [s] per part, summed over the runs, and ``this_run``."""
    start: int
    """Rounds finished before this run (0: a fresh run)."""
    planner: Path
    """``planner_ppo.pt``."""
    editor: Path
    """``editor.pt``."""
    recordings: list[Path]


class CoTrainer:
    """The co-training of ``cfg`` (the ``marl-edit cotrain`` config, read by field) into
    ``out``: the measurement suites, the two learners, the rounds, the outputs.

    ``ck``, a checkpoint of ``ck_path`` already checked against ``fingerprint``
    (:func:`marl_edit.checkpoint.load`), resumes after its last round. ``log`` gets one line
    per phase. ``editor_hooks`` / ``planner_hooks``: extra step hooks (module docstring)."""

    def __init__(
        self,
        cfg,
        out: Path,
        ck_path: Path,
        fingerprint: dict,
        ck=None,
        *,
        log: Callable[[str], None] = lambda s: None,
        editor_hooks: tuple[EditorHook, ...] = (),
        planner_hooks: tuple[StepHook, ...] = (),
    ):
        self.cfg, self.out, self.ck_path, self.log = cfg, Path(out), ck_path, log
        self.fingerprint = fingerprint
        if ck is not None:
            check_resume_extra(ck.extra, ck_path)  # before any work: a bad field names the file
        self.times: dict[str, float] = dict(ck.extra["times"]) if ck is not None else {}
        self.t_all = time.perf_counter()
        self.weights_path, self.weights = planner_weights(cfg.planner)
        init = init_checkpoint(cfg.editor, cfg.policy)  # the editor's architecture vs policy
        w = self.weights
        # the planner that co-trains: an actor shared by its runner and the editor's env
        actor0 = ppo.build_actor(w["obs_dim"], w["hidden_dims"], w["activation"])
        actor0.load_state_dict(w["state_dict"])
        initial = ppo.PPOPlanner(
            copy.deepcopy(actor0), w["decision_period"], w["observation"], device=cfg.device
        )
        t = time.perf_counter()
        self.env_cfg = dataclasses.replace(cfg.env, device=cfg.device)
        self.pool = load_pool(self.env_cfg)
        self._timed("pool", t)
        self._measurement_suites(initial, resumed=ck is not None)
        self.before = ck.extra["before"] if ck is not None else self.measure(initial, "before")
        log(f"before: {measures_line(self.before)}")

        torch.manual_seed(cfg.seed)
        self.live = ppo.PPOPlanner(
            actor0, w["decision_period"], w["observation"], device=cfg.device
        )
        self._learners(init)
        self.finals: list[Scenario] = []
        self.ed = {"episodes": 0, "collided": 0, "at_fault": 0}
        self.drive = DriveStats()
        self.editor_hooks = [self._keep_finals, *editor_hooks]
        self.planner_hooks = [self.drive.step, *planner_hooks]
        e_alg, p_alg = self.editor_runner.alg, self.planner_runner.alg
        self.models = torch.nn.ModuleDict(
            {
                "editor_actor": e_alg.actor,
                "editor_critic": e_alg.critic,
                "planner_actor": p_alg.actor,
                "planner_critic": p_alg.critic,
            }
        )
        self.mix = torch.Generator().manual_seed(cfg.seed + 1)
        self.gens = {"torch": torch.default_generator, "mix": self.mix}
        self.start, self.history = 0, []
        if ck is not None:
            self._restore(ck)

    # ------------------------------------------------------------------------------ set-up
    def _timed(self, key: str, t: float) -> None:
        self.times[key] = round(self.times.get(key, 0.0) + time.perf_counter() - t, 2)

    def _measurement_suites(self, initial, resumed: bool) -> None:
        """The held-out suite (made once, then read back) and the normal-traffic suite."""
        cfg = self.cfg
        self.suite_path, self.normal_path = self.out / SUITE_FILE, self.out / NORMAL_FILE
        t = time.perf_counter()
        if resumed and self.suite_path.is_file():
            self.suite = scenario_io.load(self.suite_path, cfg.device)
        else:
            self.log(f"held-out suite: {cfg.heldout_episodes} episodes of the initial editor")
            self.suite = heldout_suite(
                cfg.env,
                initial,
                cfg.editor,
                episodes=cfg.heldout_episodes,
                seed=cfg.heldout_seed,
                pool_seed=cfg.heldout_pool_seed,
                pool=self.pool,
                device=cfg.device,
            )
            scenario_io.save(self.suite, self.suite_path)
        self._timed("heldout_suite", t)
        t = time.perf_counter()
        self.normal, self.obs_cfg = normal_suite(cfg.normal_episodes, cfg.normal_seed)
        if not self.normal_path.is_file():
            scenario_io.save(self.normal, self.normal_path)
        self._timed("normal_suite", t)

    def measure(self, planner, when: str) -> dict:
        """``planner`` on the held-out suite (the editor's traffic mode) and in normal traffic."""
        t = time.perf_counter()
        m = {
            "heldout": drive_suite(planner, self.suite, self.env_cfg.traffic_mode),
            "normal": drive_normal(planner, self.normal, self.obs_cfg, self.cfg.normal_horizon),
        }
        self._timed(f"measure_{when}", t)
        return m

    def _learners(self, init: dict | None) -> None:
        """The editor's env and runner, the planner's buffer, env and runner."""
        cfg, w, env_cfg = self.cfg, self.weights, self.env_cfg
        period = w["decision_period"]
        rec = cfg.recording
        record_dir = rec.dir if rec.dir is not None else self.out / "recordings"
        self.editor_env = EditorVecEnv(
            env_cfg, self.live, pool=self.pool, record=rec.policy, record_dir=record_dir
        )
        self.recorder = self.editor_env.recorder
        p_env_cfg = PlannerEnvConfig(
            dataclasses.replace(
                env_cfg,
                num_envs=cfg.planner_num_envs - cfg.normal_drives,
                traffic=env_cfg.traffic_mode,
                keep_logs=False,
            ),
            buffer_capacity=cfg.buffer_capacity,
            horizon=None,  # the editor's final drives: the pool's logged window
            action_kind=ActionKind.META,
            decision_period=period,
        )
        self.buffer = ScenarioBuffer(self.pool.scenarios, cfg.buffer_capacity)
        self.planner_env = PlannerVecEnv(p_env_cfg, buffer=self.buffer)
        if cfg.normal_drives:
            t = time.perf_counter()
            normal_env = highway_planner_env(
                ("highway-v0",),
                pool_size=cfg.normal_pool_size,
                pool_seed=HIGHWAY_POOL_SEED,  # marl-edit pretrain planner-ppo's pool
                num_envs=cfg.normal_drives,
                horizon=cfg.normal_horizon,
                decision_period=period,
                seed=cfg.seed,
                device=cfg.device,
            )
            self.planner_env = MixedPlannerEnv([self.planner_env, normal_env])
            self._timed("normal_pool", t)
        self.editor_runner = QuietSaveRunner(
            HookedVecEnv(self.editor_env, self._editor_stepped),
            editor_train_cfg(cfg.policy, cfg.editor_ppo),
            log_dir=str(self.out / "tb" / "editor"),
            device=cfg.device,
        )
        self.planner_runner = QuietSaveRunner(
            HookedVecEnv(self.planner_env, self._planner_stepped),
            planner_train_cfg(cfg.planner_ppo, w["hidden_dims"], w["activation"]),
            log_dir=str(self.out / "tb" / "planner"),
            device=cfg.device,
        )
        self.planner_runner.alg.actor.load_state_dict(w["state_dict"])
        self.live.actor = self.planner_runner.alg.actor  # the editor's planner is the learner
        if init is not None:
            load_init(self.editor_runner.alg, init)

    def _restore(self, ck) -> None:
        e_alg, p_alg = self.editor_runner.alg, self.planner_runner.alg
        ck.restore(self.models, e_alg.optimizer, self.gens)
        try:
            checkpoint.check_optimizer_state(ck.extra["planner_optimizer"], p_alg.optimizer)
            p_alg.optimizer.load_state_dict(ck.extra["planner_optimizer"])
        except (RuntimeError, ValueError, KeyError, TypeError, IndexError) as e:
            raise checkpoint.CheckpointError(
                f"{self.ck_path}: field 'extra.planner_optimizer' does not fit "
                f"({' '.join(str(e).split())})"
            ) from None
        state = ck.extra["buffer"]["tensors"]
        mine = self.buffer.scenarios.tensors()
        check_state_dict(
            state, mine, self.ck_path, "extra.buffer.tensors", checkpoint.CheckpointError
        )
        for key in ("size", "cursor"):
            if ck.extra["buffer"][key] > self.buffer.capacity:
                raise checkpoint.CheckpointError(
                    f"{self.ck_path}: field 'extra.buffer.{key}' is {ck.extra['buffer'][key]}, "
                    f"more than the buffer's capacity ({self.buffer.capacity})"
                )
        e_alg.learning_rate = ck.extra["learning_rate"]["editor"]
        p_alg.learning_rate = ck.extra["learning_rate"]["planner"]
        self.editor_runner.current_learning_iteration = ck.extra["iteration"]["editor"]
        self.planner_runner.current_learning_iteration = ck.extra["iteration"]["planner"]
        restore_buffer(self.buffer, ck.extra["buffer"])
        self.start, self.history = ck.epoch, list(ck.extra["history"])
        self.log(f"resumed from {self.ck_path} after round {self.start}")

    # ------------------------------------------------------------------------------ hooks
    def _editor_stepped(self, rewards, dones, extras) -> None:
        res = self.editor_env.last_result
        for hook in self.editor_hooks:
            hook(res)

    def _planner_stepped(self, rewards, dones, extras) -> None:
        for hook in self.planner_hooks:
            hook(rewards, dones, extras)

    def _keep_finals(self, res: StepResult) -> None:
        """The finished episodes' final scenarios and their planner collisions."""
        if res.final_scenario is not None:
            self.finals.append(res.final_scenario.replace(scenario_id=()))
            rows = res.finished
            self.ed["episodes"] += rows.numel()
            self.ed["collided"] += int(res.collided[rows].sum())
            self.ed["at_fault"] += int(res.collided_at_fault[rows].sum())

    # ------------------------------------------------------------------------------ rounds
    def editor_phase(self, r: int) -> dict:
        """Round ``r``'s editor iterations, the planner frozen (eval mode; nothing updates
        it); the round's first history fields."""
        cfg = self.cfg
        last = r == cfg.rounds - 1
        self.editor_env.recorder = self.recorder if (last or cfg.record_all_rounds) else None
        t = time.perf_counter()
        self.planner_runner.alg.actor.eval()
        self.editor_env.reset(seed=cfg.env.seed + r)
        self.finals.clear()
        self.ed.update(episodes=0, collided=0, at_fault=0)
        self.editor_runner.learn(cfg.editor_iterations)
        self._timed("editor", t)
        n_ep = max(self.ed["episodes"], 1)
        return {
            "round": r + 1,
            "editor_episodes": self.ed["episodes"],
            "editor_collision": round(self.ed["collided"] / n_ep, 4),
            "editor_at_fault": round(self.ed["at_fault"] / n_ep, 4),
        }

    def planner_phase(self, r: int) -> dict:
        """The editor's finals (and base rows) into the buffer, then round ``r``'s planner
        iterations; the round's planner history fields."""
        cfg = self.cfg
        t = time.perf_counter()
        self.buffer.add(mixed_rows(self.finals, self.pool.scenarios, cfg.base_share, self.mix))
        self.finals.clear()
        self.planner_env.reset(seed=cfg.seed + 10_007 * (r + 1))
        self.drive.take()
        self.planner_runner.learn(cfg.planner_iterations)
        self._timed("planner", t)
        d = self.drive.take()
        return {
            "buffer_rows": int(self.buffer.size),
            "planner_drives": d["episodes"],
            "planner_collision": d["collision"],
            "planner_speed": d["speed"],
        }

    def train_round(self, r: int) -> dict:
        """Round ``r`` (0-based): both phases, its history row, the checkpoint."""
        row = self.editor_phase(r)
        row.update(self.planner_phase(r))
        self.history.append(row)
        self.save_round(r + 1)
        self.log(
            f"round {r + 1}/{self.cfg.rounds}: editor {row['editor_episodes']} episodes, at "
            f"fault {row['editor_at_fault']:.3f}; planner {row['planner_drives']} drives, "
            f"collision {_fmt(row['planner_collision'])}, speed {row['planner_speed']:.2f} "
            f"m/s; buffer {row['buffer_rows']} rows"
        )
        return row

    def save_round(self, done: int) -> None:
        """``checkpoint-cotrain.pt`` after ``done`` rounds: both learners, the buffer, the
        generators, the history, the before-measures, the times."""
        e_run, p_run = self.editor_runner, self.planner_runner
        checkpoint.save(
            self.ck_path,
            name=NAME,
            epoch=done,
            fingerprint=self.fingerprint,
            model=self.models,
            optimizer=e_run.alg.optimizer,
            generators=self.gens,
            extra={
                "planner_optimizer": p_run.alg.optimizer.state_dict(),
                "learning_rate": {
                    "editor": e_run.alg.learning_rate,
                    "planner": p_run.alg.learning_rate,
                },
                "iteration": {
                    "editor": e_run.current_learning_iteration,
                    "planner": p_run.current_learning_iteration,
                },
                "buffer": buffer_state(self.buffer),
                "history": self.history,
                "before": self.before,
                "times": self.times,
            },
        )

    def train(self) -> CoTraining:
        """The rounds not done yet, the two weight files, the after-measures."""
        for r in range(self.start, self.cfg.rounds):
            self.train_round(r)
        return self.finish()

    def finish(self) -> CoTraining:
        """``planner_ppo.pt`` and ``editor.pt``; the co-trained planner measured."""
        cfg, w = self.cfg, self.weights
        actor = self.planner_runner.alg.actor
        actor.eval()
        planner_out = ppo.save_weights(
            self.out / "planner_ppo.pt",
            actor,
            hidden_dims=w["hidden_dims"],
            activation=w["activation"],
            decision_period=w["decision_period"],
            observation=w["observation"],
            meta={
                "job": NAME,
                "seed": cfg.seed,
                "rounds": cfg.rounds,
                "from": str(self.weights_path),
            },
        )
        editor_out = editor_weights.save(
            self.out / "editor.pt",
            self.editor_runner,
            iteration=int(self.editor_runner.current_learning_iteration or 0),
            policy=cfg.policy,
            env=to_dict(cfg.env),
            planner="ppo",
            env_generator=self.editor_env.core.generator,
            stats={"cotrained_planner": str(planner_out)},
        )
        after = self.measure(ppo.PPOPlanner.from_file(planner_out, cfg.device), "after")
        self.log(f"after:  {measures_line(after)}")
        self.times["this_run"] = round(time.perf_counter() - self.t_all, 2)
        return CoTraining(
            before=self.before,
            after=after,
            history=self.history,
            times=self.times,
            start=self.start,
            planner=planner_out,
            editor=editor_out,
            recordings=list(self.recorder.written) if self.recorder is not None else [],
        )


def measures_line(m: dict) -> str:
    """One line of :meth:`CoTrainer.measure`'s figures."""
    h, n = m["heldout"], m["normal"]
    return (
        f"held-out at fault {_fmt(h['at_fault']['rate'])} ({h['at_fault']['k']}/"
        f"{h['at_fault']['n']}); normal collision {_fmt(n['collision']['rate'])}, speed "
        f"{n['mean_speed']:.2f} m/s"
    )


def _fmt(x) -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.3f}"
