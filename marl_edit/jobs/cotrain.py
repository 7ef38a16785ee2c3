"""``marl-edit cotrain``: the editor and the ``ppo`` planner learn in turn (robustness training).

Round r = 0 .. ``rounds`` - 1:

1. **editor phase**: ``editor_iterations`` rsl-rl PPO iterations of the editor
   (:class:`~marl_edit.env.EditorVecEnv`) against the current planner, frozen; every finished
   episode's final scenario (``env.last_result.final_scenario``) is kept;
2. **planner phase**: those finals, mixed with base scenarios of the editor's pool (for each
   final, ``base_share / (1 - base_share)`` base rows, shuffled together with a seeded
   generator), are added to the planner's :class:`~marl_edit.env.planner_vec_env.ScenarioBuffer`
   (a ring of ``buffer_capacity`` rows, started with the pool's base rows); then
   ``planner_iterations`` PPO iterations of the planner in
   :class:`~marl_edit.env.planner_vec_env.PlannerVecEnv` on draws of that buffer, editor frozen.

With ``normal_share`` > 0, that share of the planner's parallel drives runs its own
pretraining setting instead (highway-v0 reset states, reactive IDM/MOBIL traffic,
``normal_horizon`` steps: :class:`MixedPlannerEnv`), so normal driving is not forgotten: the
buffer's replayed 5 s windows alone teach it to dodge the editor's obstacles but, measured in
reactive traffic, to collide far more.

The planner's env drives the buffer in the editor env's own traffic mode
(``env.traffic_mode``: REPLAY for highway-env pools) and horizon (the pool's logged window), so
the planner learns on exactly the drives the editor made it fail. Base rows come from the
editor's pool, not from highway-env reset states: the buffer needs the editor's padding (N, L,
P, S, R, T), which highway-env resets do not have.

One ``OnPolicyRunner`` per learner lives across rounds (``runner.learn(K)`` continues the
iteration count). The editor's planner *is* the planner runner's actor (shared module, put in
eval mode for the editor phase). Both envs restart their episodes at each round with seeds that
depend only on the round index, so a resumed run continues exactly as an uninterrupted one.

Before training, and after it, the planner is measured on:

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

Outputs in ``output``: ``editor.pt`` (:mod:`marl_edit.jobs.editor_weights`), ``planner_ppo.pt``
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

import contextlib
import copy
import dataclasses
import json
import math
import os
import sys
import time
from pathlib import Path

from marl_edit import checkpoint
from marl_edit.config import ConfigError, to_dict
from marl_edit.config.fields import check_in_range, check_int
from marl_edit.env.config import EnvConfig
from marl_edit.files import atomic_text
from marl_edit.jobs import checks
from marl_edit.jobs.choices import RecordConfig
from marl_edit.jobs.editor_weights import PolicyConfig
from marl_edit.jobs.train import PPOConfig
from marl_edit.record.policy import RecordMode

NAME = "cotrain"
NOT_FINGERPRINTED = ("rounds", "output", "progress", "device", "recording")
"""Config fields a resumed run may change."""
SUITE_FILE = "heldout_suite.scn.safetensors"
NORMAL_FILE = "normal_suite.scn.safetensors"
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
    ``normal_horizon`` steps (:class:`MixedPlannerEnv`)."""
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


# ---------------------------------------------------------------------------------- planner env
class MixedPlannerEnv:
    """Several :class:`~marl_edit.env.planner_vec_env.PlannerVecEnv` side by side as one rsl-rl
    ``VecEnv`` (their rows concatenated in order: ``envs[0]``'s first). All must share the
    observation and action shapes; each keeps its own buffer, traffic mode and horizon.

    ``extras["log"]``: per-step means weighted by each env's B; ``episode/...`` rates weighted
    by the drives that ended in each env (absent when none did)."""

    def __init__(self, envs):
        self.envs = list(envs)
        self.sizes = [e.num_envs for e in self.envs]
        self.num_envs = sum(self.sizes)
        self.num_actions = self.envs[0].num_actions
        self.max_episode_length = max(int(e.max_episode_length) for e in self.envs)
        self.device = self.envs[0].device
        self.cfg = self.envs[0].cfg

    @property
    def episode_length_buf(self):
        import torch

        return torch.cat([e.episode_length_buf for e in self.envs])

    def get_observations(self):
        import torch

        return torch.cat([e.get_observations() for e in self.envs], 0)

    def reset(self, seed: int | None = None):
        for i, e in enumerate(self.envs):
            e.reset(None if seed is None else seed + i)
        return self.get_observations()

    def step(self, actions):
        import torch

        parts = [e.step(a) for e, a in zip(self.envs, actions.split(self.sizes), strict=True)]
        obs = torch.cat([p[0] for p in parts], 0)
        rewards = torch.cat([p[1] for p in parts])
        dones = torch.cat([p[2] for p in parts])
        time_outs = torch.cat([p[3]["time_outs"] for p in parts])
        log = {}
        for key in dict.fromkeys(k for p in parts for k in p[3]["log"]):
            w = [
                (p[3]["log"][key], float(p[2].sum()) if key.startswith("episode/") else float(n))
                for p, n in zip(parts, self.sizes, strict=True)
                if key in p[3]["log"]
            ]
            total = sum(c for _, c in w)
            if total > 0:
                log[key] = (sum(v.double() * c for v, c in w) / total).to(torch.float32)
        return obs, rewards, dones, {"time_outs": time_outs, "log": log}


# ---------------------------------------------------------------------------------- measures
def _rate(k: int, n: int) -> dict:
    """k / n with its 95 % Wilson interval."""
    from marl_edit.metrics.collision_rate import wilson_interval

    lo, hi = wilson_interval(k, n)
    return {"k": int(k), "n": int(n), "rate": k / n if n else None, "ci95": [lo, hi]}


def drive_suite(planner, suite, traffic) -> dict:
    """The planner on the held-out suite (its logged window, ``traffic``): collision and
    at-fault rates (invalid drives left out), mean AV speed [m/s] over the steps driven."""
    from marl_edit.sim.rollout import rollout

    out = rollout(suite, planner, traffic=traffic)
    valid = ~out.invalid
    return {
        "collision": _rate(int((out.collided & valid).sum()), int(valid.sum())),
        "at_fault": _rate(int((out.collided_at_fault & valid).sum()), int(valid.sum())),
        "mean_speed": _mean_speed(out),
    }


def drive_normal(planner, scenarios, obs_config, horizon: int) -> dict:
    """The planner in normal traffic (reactive IDM/MOBIL, ``horizon`` steps)."""
    from marl_edit.sim.rollout import rollout

    out = rollout(scenarios, planner, horizon, traffic="idm", reactive=True, obs_config=obs_config)
    n = out.collided.numel()
    return {
        "collision": _rate(int(out.collided.sum()), n),
        "at_fault": _rate(int(out.collided_at_fault.sum()), n),
        "mean_speed": _mean_speed(out),
    }


def _mean_speed(out) -> float:
    """Mean AV speed [m/s] over each drive's steps up to its first collision (inclusive)."""
    import torch

    H = out.collision.shape[1]
    steps = torch.arange(H)[None, :]
    last = torch.where(
        out.collided, out.first_collision, torch.full_like(out.first_collision, H - 1)
    )
    mask = steps <= last[:, None]
    speed = out.ego[:, 1:, 3].double()
    return round(float((speed * mask).sum() / mask.sum()), 4)


# ---------------------------------------------------------------------------------- set-up
def _planner_weights(cfg: Config) -> tuple[Path, dict]:
    from marl_edit.planners import ppo

    path = ppo.SHIPPED if cfg.planner == "ppo" else Path(cfg.planner).expanduser()
    try:
        return path, ppo.load_weights(path)
    except ppo.PlannerWeightsError as e:
        raise ConfigError(f"planner: {e}") from None


def _editor_train_config(cfg: Config):
    """The ``marl-edit train`` config of the editor part (its rsl-rl config and init check)."""
    from marl_edit.jobs import train

    return train.Config(
        iterations=cfg.editor_iterations,
        planner="idm",  # unused: the co-trained planner drives the editor's episodes
        seed=cfg.seed,
        init=cfg.editor,
        device=cfg.device,
        env=cfg.env,
        ppo=cfg.editor_ppo,
        policy=cfg.policy,
    )


def _planner_train_config(cfg: Config, weights: dict):
    from marl_edit.jobs import pretrain_planner_ppo

    return pretrain_planner_ppo.Config(
        seed=cfg.seed,
        num_envs=cfg.planner_num_envs,
        decision_period=weights["decision_period"],
        horizon=weights["decision_period"],  # unused here: the buffer's window is the horizon
        hidden_dims=tuple(weights["hidden_dims"]),
        activation=weights["activation"],
        ppo=cfg.planner_ppo,
        device=cfg.device,
    )


def _log(cfg: Config, text: str) -> None:
    if cfg.progress:
        print(f"{NAME}: {text}", file=sys.stderr, flush=True)


def make_heldout_suite(cfg: Config, pool, planner, path: Path):
    """Final scenarios of ``heldout_episodes`` episodes of the initial editor (sampled actions,
    seed ``heldout_seed``) against ``planner``, as one batch saved to ``path``."""
    import torch

    from marl_edit.env import EditorVecEnv
    from marl_edit.jobs import editor_weights
    from marl_edit.jobs.generate import checkpoint_path
    from marl_edit.scenario import Scenario
    from marl_edit.scenario import io as scenario_io

    env_cfg = dataclasses.replace(
        cfg.env,
        num_envs=min(cfg.env.num_envs, cfg.heldout_episodes),
        seed=cfg.heldout_seed,
        device=cfg.device,
        keep_logs=False,
    )
    if env_cfg.pool_spec.kind.is_highway_env:  # unseen base scenes
        env_cfg = dataclasses.replace(env_cfg, pool_seed=cfg.heldout_pool_seed)
        pool = None
    env = EditorVecEnv(env_cfg, planner, pool=pool)
    actor, _ = editor_weights.load_actor(
        checkpoint_path(cfg.editor), env.get_observations(), cfg.device
    )
    torch.manual_seed(cfg.heldout_seed)
    finals, n = [], 0
    with torch.inference_mode():
        obs = env.get_observations()
        while n < cfg.heldout_episodes:
            obs, _, _, _ = env.step(actor(obs, stochastic_output=True))
            res = env.last_result
            if res.final_scenario is not None:
                finals.append(res.final_scenario.replace(scenario_id=()))
                n += res.final_scenario.batch_size
    suite = Scenario.stack(finals).index(list(range(cfg.heldout_episodes)))
    suite = suite.replace(**{k: v.clone() for k, v in suite.tensors().items()})
    scenario_io.save(suite, path)
    return suite


def make_normal_suite(cfg: Config, path: Path):
    """highway-v0 reset states (module docstring), saved to ``path``; (scenarios, obs config)."""
    from marl_edit.planners.highway_env import initial_scenarios
    from marl_edit.scenario import io as scenario_io
    from marl_edit.sim.planner import ActionKind

    sc, obs_cfg, _, _ = initial_scenarios(
        "highway-v0", ActionKind.META, cfg.normal_episodes, cfg.normal_seed
    )
    if not path.is_file():
        scenario_io.save(sc, path)
    return sc, obs_cfg


# ---------------------------------------------------------------------------------- buffer mix
def mixed_rows(finals: list, base, base_share: float, generator):
    """The rows a round adds to the planner's buffer: every final scenario plus
    round(K * s / (1 - s)) base rows drawn uniformly (K finals, s = ``base_share``), shuffled
    together (``generator``, CPU). None without finals."""
    import torch

    from marl_edit.scenario import Scenario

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


def _buffer_state(buffer) -> dict:
    return {
        "tensors": {k: v.detach().cpu().clone() for k, v in buffer.scenarios.tensors().items()},
        "size": int(buffer.size),
        "cursor": int(buffer.cursor),
        "added": int(buffer.added),
    }


def _restore_buffer(buffer, state: dict) -> None:
    for k, v in buffer.scenarios.tensors().items():
        v.copy_(state["tensors"][k].to(v.device))
    buffer.size, buffer.cursor, buffer.added = state["size"], state["cursor"], state["added"]


# ---------------------------------------------------------------------------------- run
def _quiet(progress: bool):
    """rsl-rl prints tables on stdout: send them to stderr (or nowhere); stdout stays the
    summary's."""
    sink = sys.stderr if progress else open(os.devnull, "w")  # noqa: SIM115
    stack = contextlib.ExitStack()
    stack.callback(lambda: sink is sys.stderr or sink.close())
    stack.enter_context(contextlib.redirect_stdout(sink))
    return stack


def run(cfg: Config) -> dict:
    """Co-train (or resume); returns the report."""
    import torch

    checks.require_device(cfg.device)
    out = checks.writable("output", cfg.output_dir(), folder=True)
    fp = checkpoint.fingerprint(cfg, exclude=NOT_FINGERPRINTED)
    ck_path = out / f"checkpoint-{NAME}.pt"
    ck = checkpoint.load(ck_path, name=NAME, fingerprint=fp) if ck_path.is_file() else None
    threads = torch.get_num_threads()
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    try:
        out.mkdir(parents=True, exist_ok=True)
        with _quiet(cfg.progress):
            return _run(cfg, out, fp, ck_path, ck)
    finally:
        torch.set_num_threads(threads)


def _run(cfg: Config, out: Path, fp: dict, ck_path: Path, ck) -> dict:
    import torch
    from rsl_rl.runners import OnPolicyRunner

    from marl_edit.env import EditorVecEnv
    from marl_edit.env.planner_vec_env import PlannerEnvConfig, PlannerVecEnv, ScenarioBuffer
    from marl_edit.jobs import editor_weights, pretrain_planner_ppo, train
    from marl_edit.planners import ppo
    from marl_edit.scenario import io as scenario_io
    from marl_edit.sim.planner import ActionKind

    times: dict[str, float] = dict(ck.extra["times"]) if ck is not None else {}

    def timed(key: str, t: float) -> None:
        times[key] = round(times.get(key, 0.0) + time.perf_counter() - t, 2)

    t_all = time.perf_counter()
    weights_path, weights = _planner_weights(cfg)
    tcfg = _editor_train_config(cfg)
    init = train.init_weights(tcfg)  # checks the editor's architecture against ``policy``
    pcfg = _planner_train_config(cfg, weights)
    period = weights["decision_period"]

    # the planner that co-trains: an actor shared by its runner and the editor's env
    actor0 = ppo.build_actor(weights["obs_dim"], weights["hidden_dims"], weights["activation"])
    actor0.load_state_dict(weights["state_dict"])
    initial = ppo.PPOPlanner(
        copy.deepcopy(actor0), period, weights["observation"], device=cfg.device
    )

    t = time.perf_counter()
    from marl_edit.env.pool import load_pool

    env_cfg = dataclasses.replace(cfg.env, device=cfg.device)
    pool = load_pool(env_cfg)
    timed("pool", t)

    # ---- the fixed measurement suites and the "before" figures
    suite_path, normal_path = out / SUITE_FILE, out / NORMAL_FILE
    t = time.perf_counter()
    if ck is not None and suite_path.is_file():
        suite = scenario_io.load(suite_path, cfg.device)
    else:
        _log(cfg, f"held-out suite: {cfg.heldout_episodes} episodes of the initial editor")
        suite = make_heldout_suite(cfg, pool, initial, suite_path)
    timed("heldout_suite", t)
    t = time.perf_counter()
    normal, obs_cfg = make_normal_suite(cfg, normal_path)
    timed("normal_suite", t)
    traffic = env_cfg.traffic_mode
    if ck is not None:
        before = ck.extra["before"]
    else:
        t = time.perf_counter()
        before = {
            "heldout": drive_suite(initial, suite, traffic),
            "normal": drive_normal(initial, normal, obs_cfg, cfg.normal_horizon),
        }
        timed("measure_before", t)
    _log(cfg, f"before: {_line(before)}")

    # ---- the two learners
    torch.manual_seed(cfg.seed)
    rec = cfg.recording
    record_dir = rec.dir if rec.dir is not None else out / "recordings"
    live = ppo.PPOPlanner(actor0, period, weights["observation"], device=cfg.device)
    editor_env = EditorVecEnv(env_cfg, live, pool=pool, record=rec.policy, record_dir=record_dir)
    recorder = editor_env.recorder
    p_env_cfg = PlannerEnvConfig(
        dataclasses.replace(
            env_cfg, num_envs=cfg.planner_num_envs, traffic=traffic, keep_logs=False
        ),
        buffer_capacity=cfg.buffer_capacity,
        horizon=None,  # the editor's final drives: the pool's logged window
        action_kind=ActionKind.META,
        decision_period=period,
    )
    buffer = ScenarioBuffer(pool.scenarios, cfg.buffer_capacity)
    buffer_env = PlannerVecEnv(
        dataclasses.replace(
            p_env_cfg,
            env=dataclasses.replace(
                p_env_cfg.env, num_envs=cfg.planner_num_envs - cfg.normal_drives
            ),
        ),
        buffer=buffer,
    )
    planner_env = buffer_env
    if cfg.normal_drives:
        t = time.perf_counter()
        normal_env = pretrain_planner_ppo.build_env(
            dataclasses.replace(
                pcfg,
                num_envs=cfg.normal_drives,
                pool_size=cfg.normal_pool_size,
                horizon=cfg.normal_horizon,
            )
        )
        planner_env = MixedPlannerEnv([buffer_env, normal_env])
        timed("normal_pool", t)
    editor_runner = OnPolicyRunner(
        editor_env, train.train_cfg(tcfg), log_dir=str(out / "tb" / "editor"), device=cfg.device
    )
    planner_runner = OnPolicyRunner(
        planner_env,
        pretrain_planner_ppo.train_cfg(pcfg),
        log_dir=str(out / "tb" / "planner"),
        device=cfg.device,
    )
    for runner in (editor_runner, planner_runner):  # no pickled rsl-rl save per learn() call:
        runner.save = lambda path, infos=None: None  # ours are the files (module docstring)
    p_alg, e_alg = planner_runner.alg, editor_runner.alg
    p_alg.actor.load_state_dict(weights["state_dict"])
    live.actor = p_alg.actor  # the editor's planner is the learner itself
    if init is not None:
        e_alg.actor.load_state_dict(init["actor"], strict=True)
        if init["critic"]:
            e_alg.critic.load_state_dict(init["critic"], strict=True)
    models = torch.nn.ModuleDict(
        {
            "editor_actor": e_alg.actor,
            "editor_critic": e_alg.critic,
            "planner_actor": p_alg.actor,
            "planner_critic": p_alg.critic,
        }
    )
    mix = torch.Generator().manual_seed(cfg.seed + 1)
    gens = {"torch": torch.default_generator, "mix": mix}
    start, history = 0, []
    if ck is not None:
        ck.restore(models, e_alg.optimizer, gens)
        p_alg.optimizer.load_state_dict(ck.extra["planner_optimizer"])
        e_alg.learning_rate = ck.extra["learning_rate"]["editor"]
        p_alg.learning_rate = ck.extra["learning_rate"]["planner"]
        editor_runner.current_learning_iteration = ck.extra["iteration"]["editor"]
        planner_runner.current_learning_iteration = ck.extra["iteration"]["planner"]
        _restore_buffer(buffer, ck.extra["buffer"])
        start, history = ck.epoch, list(ck.extra["history"])
        _log(cfg, f"resumed from {ck_path} after round {start}")

    # ---- per-step bookkeeping
    finals: list = []
    ed = {"episodes": 0, "collided": 0, "at_fault": 0}
    e_step = editor_env.step

    def editor_step(actions):
        result = e_step(actions)
        res = editor_env.last_result
        if res.final_scenario is not None:
            finals.append(res.final_scenario.replace(scenario_id=()))
            rows = res.finished
            ed["episodes"] += rows.numel()
            ed["collided"] += int(res.collided[rows].sum())
            ed["at_fault"] += int(res.collided_at_fault[rows].sum())
        return result

    editor_env.step = editor_step
    drive = pretrain_planner_ppo.DriveStats()
    p_step = planner_env.step

    def planner_step(actions):
        o, r, d, ex = p_step(actions)
        drive.step(r, d, ex)
        return o, r, d, ex

    planner_env.step = planner_step

    def save_round(done: int) -> None:
        checkpoint.save(
            ck_path,
            name=NAME,
            epoch=done,
            fingerprint=fp,
            model=models,
            optimizer=e_alg.optimizer,
            generators=gens,
            extra={
                "planner_optimizer": p_alg.optimizer.state_dict(),
                "learning_rate": {"editor": e_alg.learning_rate, "planner": p_alg.learning_rate},
                "iteration": {
                    "editor": editor_runner.current_learning_iteration,
                    "planner": planner_runner.current_learning_iteration,
                },
                "buffer": _buffer_state(buffer),
                "history": history,
                "before": before,
                "times": times,
            },
        )

    # ---- rounds
    for r in range(start, cfg.rounds):
        last = r == cfg.rounds - 1
        editor_env.recorder = recorder if (last or cfg.record_all_rounds) else None
        # editor phase: the planner frozen (eval mode; nothing updates it)
        t = time.perf_counter()
        p_alg.actor.eval()
        editor_env.reset(seed=cfg.env.seed + r)
        finals.clear()
        ed.update(episodes=0, collided=0, at_fault=0)
        editor_runner.learn(cfg.editor_iterations)
        timed("editor", t)
        n_ep = max(ed["episodes"], 1)
        row = {
            "round": r + 1,
            "editor_episodes": ed["episodes"],
            "editor_collision": round(ed["collided"] / n_ep, 4),
            "editor_at_fault": round(ed["at_fault"] / n_ep, 4),
        }
        # planner phase: the editor's finals (and base rows) into the buffer
        t = time.perf_counter()
        buffer.add(mixed_rows(finals, pool.scenarios, cfg.base_share, mix))
        finals.clear()
        planner_env.reset(seed=cfg.seed + 10_007 * (r + 1))
        drive.take()
        planner_runner.learn(cfg.planner_iterations)
        timed("planner", t)
        d = drive.take()
        row.update(
            buffer_rows=int(buffer.size),
            planner_drives=d["episodes"],
            planner_collision=d["collision"],
            planner_speed=d["speed"],
        )
        history.append(row)
        save_round(r + 1)
        _log(
            cfg,
            f"round {r + 1}/{cfg.rounds}: editor {row['editor_episodes']} episodes, at fault "
            f"{row['editor_at_fault']:.3f}; planner {row['planner_drives']} drives, collision "
            f"{_fmt(row['planner_collision'])}, speed {row['planner_speed']:.2f} m/s; buffer "
            f"{row['buffer_rows']} rows",
        )

    # ---- outputs
    p_alg.actor.eval()
    weights_out = ppo.save_weights(
        out / "planner_ppo.pt",
        p_alg.actor,
        hidden_dims=weights["hidden_dims"],
        activation=weights["activation"],
        decision_period=period,
        observation=weights["observation"],
        meta={"job": NAME, "seed": cfg.seed, "rounds": cfg.rounds, "from": str(weights_path)},
    )
    editor_out = editor_weights.save(
        out / "editor.pt",
        editor_runner,
        iteration=int(editor_runner.current_learning_iteration or 0),
        policy=cfg.policy,
        env=to_dict(cfg.env),
        planner="ppo",
        env_generator=editor_env.core.generator,
        stats={"cotrained_planner": str(weights_out)},
    )
    trained = ppo.PPOPlanner.from_file(weights_out, cfg.device)
    t = time.perf_counter()
    after = {
        "heldout": drive_suite(trained, suite, traffic),
        "normal": drive_normal(trained, normal, obs_cfg, cfg.normal_horizon),
    }
    timed("measure_after", t)
    _log(cfg, f"after:  {_line(after)}")
    times["this_run"] = round(time.perf_counter() - t_all, 2)
    rep = _report(cfg, before, after, history, times, out, start)
    rep["files"] = {
        "planner": str(weights_out),
        "editor": str(editor_out),
        "checkpoint": str(ck_path),
        "heldout_suite": str(suite_path),
        "normal_suite": str(normal_path),
        "tensorboard": [str(out / "tb" / "editor"), str(out / "tb" / "planner")],
        "recordings": [str(p) for p in recorder.written] if recorder is not None else [],
    }
    atomic_text(out / "report.json", json.dumps(rep, indent=1))
    atomic_text(out / "report.md", report_md(rep))
    return rep


def _rel(a, b):
    """(b - a) / a; None when a is 0 or missing."""
    if a is None or b is None or a == 0:
        return None
    return round((b - a) / a, 4)


def _report(cfg, before, after, history, times, out, start) -> dict:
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
        "output": str(out),
        "rounds": cfg.rounds,
        "resumed_from_round": start or None,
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
        "seconds": times,
        "history": history,
    }


def _fmt(x) -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.3f}"


def _line(m: dict) -> str:
    h, n = m["heldout"], m["normal"]
    return (
        f"held-out at fault {_fmt(h['at_fault']['rate'])} ({h['at_fault']['k']}/"
        f"{h['at_fault']['n']}); normal collision {_fmt(n['collision']['rate'])}, speed "
        f"{n['mean_speed']:.2f} m/s"
    )


def _ci(r: dict) -> str:
    lo, hi = r["ci95"]
    return f"{_fmt(r['rate'])} [{_fmt(lo)}, {_fmt(hi)}] ({r['k']}/{r['n']})"


def report_md(rep: dict) -> str:
    b, a, rc = rep["before"], rep["after"], rep["relative_change"]

    def pct(x):
        return "-" if x is None else f"{100 * x:+.1f} %"

    rows = [
        (
            "held-out suite, at-fault rate",
            _ci(b["heldout"]["at_fault"]),
            _ci(a["heldout"]["at_fault"]),
            pct(rc["heldout_at_fault"]),
        ),
        (
            "held-out suite, collision rate",
            _ci(b["heldout"]["collision"]),
            _ci(a["heldout"]["collision"]),
            "",
        ),
        (
            "normal traffic, collision rate",
            _ci(b["normal"]["collision"]),
            _ci(a["normal"]["collision"]),
            pct(rc["normal_collision"]),
        ),
        (
            "normal traffic, at-fault rate",
            _ci(b["normal"]["at_fault"]),
            _ci(a["normal"]["at_fault"]),
            "",
        ),
        (
            "normal traffic, mean speed [m/s]",
            f"{b['normal']['mean_speed']:.2f}",
            f"{a['normal']['mean_speed']:.2f}",
            pct(rc["normal_mean_speed"]),
        ),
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
        f"  before: {_line(rep['before'])}\n  after:  {_line(rep['after'])}\n"
        f"  criteria: {rep['criteria']}\n  seconds: {rep['seconds']}"
    )
