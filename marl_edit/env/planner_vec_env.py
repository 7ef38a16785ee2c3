"""The planner's rsl-rl view: :class:`PlannerVecEnv`, an ``rsl_rl.env.VecEnv`` in which the
planner drives scenarios drawn from a :class:`ScenarioBuffer` that the editor fills (the
co-training view of DESIGN.md, "Multi-agent shape").

    from rsl_rl.runners import OnPolicyRunner
    env = PlannerVecEnv(PlannerEnvConfig(EnvConfig(pool="highway", num_envs=256)))
    env.buffer.add(step_result.final_scenario)       # the editor's finished scenes, as they come
    train_cfg = {..., "obs_groups": OBS_GROUPS}      # actor and critic both read "policy"
    OnPolicyRunner(env, train_cfg, log_dir=None).learn(100)

Each of the B envs drives one scenario closed-loop with :mod:`marl_edit.sim.engine` through the
drive core (:mod:`marl_edit.env.drive`, the rules of the AEC view's drive too): the AV (agent 0)
by the policy's (acceleration [m/s^2], steering [rad]), clipped to highway-env's
``ContinuousAction`` ranges (:data:`~marl_edit.env.drive.MAX_ACCEL`,
:data:`~marl_edit.env.drive.MAX_STEER`), the other agents in ``EnvConfig.traffic_mode`` (replay
for highway-env pools, replay with IDM braking for real data).

Observations (a ``TensorDict`` with batch size [B]):

- ``"policy"`` [B, V*F] float32: highway-env's ``Kinematics`` table of the AV
  (``engine.observe(state).kinematics``, normalised and clipped), flattened per env;
- ``"kinematics"`` [B, V, F] float32: the same table, structured.

One :meth:`PlannerVecEnv.step` is one decision of the drive core
(:func:`~marl_edit.env.drive.decide`): ``decision_period`` 0.1 s steps (default 1), a
meta-action at the first and IDLE at the others (``decision_period`` 10 = highway-env's default
``policy_frequency`` of 1 Hz), a continuous action held. Its reward is the decision's
(:func:`~marl_edit.env.drive.drive_reward`: collision, high speed, on road; the mean of the
steps' rewards, a drive that ends inside the period: the sum up to its end over the period).

Episode ends (``dones`` [B] long, 1 where the env ended and was reset): those of the drive core,
with ``max_episode_length`` 0.1 s steps (the horizon) as the time-out (``extras["time_outs"]``
True there) and ``end_on_offroad`` from the config:

- a collision of the AV (a terminal state);
- the AV off the drivable area after the step, with ``end_on_offroad`` (a terminal state);
- ``max_episode_length`` steps: a time-out (PPO bootstraps it with gamma * V(s)).

Finished rows restart at once (:func:`marl_edit.sim.engine.reset_where`, batched) from new draws
of the buffer; the other rows go on untouched. :attr:`PlannerVecEnv.reset_mask` says which rows
restarted in the last step (a planner-protocol driver resets exactly those rows).

Extras ``"log"`` (0-dim float32 tensors; rsl-rl averages each key over an iteration's steps and
skips steps where a key is absent): the decision's log (:func:`~marl_edit.env.drive.step_log`):

- ``reward/<term>`` (:data:`~marl_edit.env.drive.DRIVE_TERMS`) and ``reward/total``: means over
  all B rows; ``drive/speed``: mean AV speed [m/s] after the step;
- over the rows that finished this step (absent when none did): ``episode/collision``,
  ``episode/collision_at_fault`` (:func:`marl_edit.sim.engine.contacts`), ``episode/offroad``
  (left the road at some step of the episode), ``episode/time_out`` and ``episode/length``
  (steps).
"""

from __future__ import annotations

import contextlib
import dataclasses
from pathlib import Path

import torch
from rsl_rl.env import VecEnv
from tensordict import TensorDict

from marl_edit.config import ConfigError
from marl_edit.config.fields import check_int
from marl_edit.edits.log import EditLog
from marl_edit.env.config import EnvConfig
from marl_edit.env.drive import NUM_META, DriveReward, DriveRules, DriveTraces, decide
from marl_edit.env.pool import Pool, load_pool
from marl_edit.env.recording import timestamp
from marl_edit.errors import InputError
from marl_edit.record.episode import EpisodeWriter, config_hash
from marl_edit.record.policy import RecordingPolicy, RecordMode, default_folder
from marl_edit.scenario import Scenario
from marl_edit.sim import engine
from marl_edit.sim.planner import ActionKind, Observation
from marl_edit.sim.rollout import Rollout
from marl_edit.sim.traffic import TrafficMode

POLICY_GROUP = "policy"
KINEMATICS_KEY = "kinematics"
OBS_GROUPS = {"actor": [POLICY_GROUP], "critic": [POLICY_GROUP]}
"""``obs_groups`` of an rsl-rl train config for the flat MLP actor and critic (copy it: rsl-rl
writes the resolved groups back into the config)."""


# ---------------------------------------------------------------------------------- buffer
class ScenarioBuffer:
    """A ring buffer of at most ``capacity`` padded scenarios, kept as one batched
    :class:`Scenario` on the template's device.

    Built from ``initial`` (the pool's base scenarios): its first ``capacity`` rows fill the
    buffer (all of them if fewer), so sampling works before the editor added anything.
    :meth:`add` writes new rows over the oldest ones once the buffer is full. Every added batch
    must have the initial rows' shapes (N, T, L, P, S, R), ``t_now`` and ``dt``: the editor's
    final scenarios do (edits keep the pool's padding). Provenance strings (``scenario_id``) are
    not kept.
    """

    def __init__(self, initial: Scenario, capacity: int):
        check_int("ScenarioBuffer.capacity", capacity, 1)
        if initial.batch_size < 1:
            raise InputError("ScenarioBuffer: the initial scenarios are empty")
        self.capacity = capacity
        n = min(initial.batch_size, capacity)
        # storage of ``capacity`` rows (rows >= size are placeholders, never sampled)
        fill = torch.arange(capacity, device=initial.device) % n
        self.scenarios = _rows(initial, fill)
        """The stored rows. Shape: [capacity, N, T, ...]; only the first :attr:`size` are live."""
        self.size = n
        """Rows filled so far (<= capacity)."""
        self.cursor = n % capacity
        """Next row :meth:`add` writes."""
        self.added = 0
        """Scenarios added since construction (the initial rows not counted)."""

    @classmethod
    def from_pool(cls, pool: Pool, capacity: int) -> ScenarioBuffer:
        """A buffer started with the pool's base scenarios."""
        return cls(pool.scenarios, capacity)

    def __len__(self) -> int:
        return self.size

    def add(self, scenarios: Scenario | None) -> None:
        """Append ``scenarios`` ([K], e.g. ``StepResult.final_scenario``; None or K = 0 adds
        nothing), overwriting the oldest rows when full. K > capacity keeps the last
        ``capacity`` rows."""
        if scenarios is None or scenarios.batch_size == 0:
            return
        old = self.scenarios
        bad = [
            k
            for k, v in scenarios.tensors().items()
            if v.shape[1:] != getattr(old, k).shape[1:] or v.dtype != getattr(old, k).dtype
        ]
        if bad or scenarios.t_now != old.t_now or scenarios.dt != old.dt:
            what = f"field {bad[0]!r}" if bad else "t_now / dt"
            raise InputError(
                f"ScenarioBuffer.add: the scenarios' {what} does not match the buffer's padding"
            )
        k = scenarios.batch_size
        skip = max(0, k - self.capacity)
        pos = (self.cursor + skip + torch.arange(k - skip, device=old.device)) % self.capacity
        src = torch.arange(skip, k, device=scenarios.device)
        for name, v in old.tensors().items():  # the storage is ours: write in place
            v.index_copy_(0, pos, getattr(scenarios, name).index_select(0, src).to(v.device))
        self.cursor = (self.cursor + k) % self.capacity
        self.size = min(self.size + k, self.capacity)
        self.added += k

    def draw(self, generator: torch.Generator, k: int) -> torch.Tensor:
        """``k`` indices of live rows, uniform with replacement (CPU ``generator``). long [k]
        (CPU)."""
        return torch.randint(0, self.size, (k,), generator=generator)

    def sample(self, generator: torch.Generator, k: int) -> Scenario:
        """``k`` scenarios drawn uniformly with replacement (:meth:`draw`). Shape: [k, ...]."""
        return self.rows(self.draw(generator, k))

    def rows(self, index: torch.Tensor) -> Scenario:
        """The stored scenarios at ``index`` [k] (copies)."""
        return _rows(self.scenarios, index.to(self.scenarios.device))


def _rows(sc: Scenario, index: torch.Tensor) -> Scenario:
    """``sc`` at rows ``index`` without a host read (``Scenario.index`` lists the ids)."""
    return sc.replace(
        **{k: v.index_select(0, index) for k, v in sc.tensors().items()}, scenario_id=()
    )


# ---------------------------------------------------------------------------------- config
@dataclasses.dataclass(frozen=True)
class PlannerEnvConfig:
    """The planner's co-training env: the editing env's config (pool, B, seed, device, traffic)
    plus the drive's own settings."""

    env: EnvConfig = EnvConfig()
    """Pool (the buffer's initial rows), ``num_envs`` (B), ``seed`` (the draws' generator),
    ``traffic_mode`` and ``device``."""
    buffer_capacity: int = 1024
    """Scenarios kept in the :class:`ScenarioBuffer`."""
    horizon: int | None = None
    """Steps of an episode before it times out (``max_episode_length``); None = the logged
    future of the scenarios (T - 1 - t_now). At most that, unless the traffic is reactive IDM
    (which drives from the state at ``t_now`` and needs no logged future)."""
    end_on_offroad: bool = True
    """Leaving the drivable area ends the episode (a terminal state)."""
    reward: DriveReward = DriveReward()
    action_kind: ActionKind = ActionKind.CONTINUOUS
    """continuous: (accel [m/s^2], steer [rad]) [B, 2]; meta: highway-env's DiscreteMetaAction,
    one index [B, 1] (0 LANE_LEFT, 1 IDLE, 2 LANE_RIGHT, 3 FASTER, 4 SLOWER) tracked by
    highway-env's controllers (``sim.controllers.meta_action_control``)."""

    decision_period: int = 1
    """0.1 s steps per decision (per :meth:`PlannerVecEnv.step`): a meta-action is applied at
    the first step and IDLE at the others (highway-env's ``policy_frequency`` = 10 Hz /
    ``decision_period``: 10 is its default 1 Hz); a continuous action is held."""

    def __post_init__(self):
        if not isinstance(self.env, EnvConfig):
            raise ConfigError(f"PlannerEnvConfig.env must be an EnvConfig, got {self.env!r}")
        check_int("PlannerEnvConfig.decision_period", self.decision_period, 1)
        check_int("PlannerEnvConfig.buffer_capacity", self.buffer_capacity, 1)
        if self.horizon is not None:
            check_int("PlannerEnvConfig.horizon", self.horizon, 1)
        if not isinstance(self.end_on_offroad, bool):
            raise ConfigError(
                f"PlannerEnvConfig.end_on_offroad must be a bool, got {self.end_on_offroad!r}"
            )
        if not isinstance(self.reward, DriveReward):
            raise ConfigError(f"PlannerEnvConfig.reward must be a DriveReward, got {self.reward!r}")
        if not isinstance(self.action_kind, ActionKind):
            raise ConfigError(
                f"PlannerEnvConfig.action_kind must be an ActionKind, got {self.action_kind!r}"
            )


# ---------------------------------------------------------------------------------- env
def _mode():
    """Run the simulation in inference mode (the engine refreshes scratch tables in place, which
    must always happen in one mode); a no-op when the caller (rsl-rl's rollout) is in it."""
    return contextlib.nullcontext() if torch.is_inference_mode_enabled() else torch.inference_mode()


def _out(x: torch.Tensor) -> torch.Tensor:
    """An output tensor usable by the caller: cloned out of inference mode when the caller is
    not in it."""
    return x if torch.is_inference_mode_enabled() else x.clone()


class PlannerVecEnv(VecEnv):
    """rsl-rl ``VecEnv`` of B closed-loop drives over buffer draws (module docstring).

    ``pool`` shares a loaded pool (else :func:`~marl_edit.env.pool.load_pool` of ``cfg.env``);
    ``buffer`` shares a :class:`ScenarioBuffer` (else one of ``cfg.buffer_capacity`` started
    from the pool).

    Attributes: ``num_envs`` (B), ``num_actions`` (2: accel, steer; 1: a meta-action index with
    ``action_kind`` META), ``max_episode_length`` (the
    horizon), ``episode_length_buf`` ([B] long: steps of each env's episode, 0 after a reset),
    ``device``, ``cfg`` (the :class:`PlannerEnvConfig`), :attr:`state` (the engine's
    :class:`~marl_edit.sim.engine.SimState`, built in inference mode: run engine calls on it
    under ``torch.inference_mode()``), :attr:`buffer`, :attr:`reset_mask` ([B] bool: the rows
    that (re)started in the last :meth:`step` or :meth:`reset`; a planner-protocol driver calls
    ``planner.reset(state.scenario, state.geometry, reset_mask)`` after each step where any did).
    """

    def __init__(
        self,
        cfg: PlannerEnvConfig | None = None,
        *,
        pool: Pool | None = None,
        buffer: ScenarioBuffer | None = None,
        record: RecordingPolicy = RecordingPolicy(),
        record_dir: str | Path | None = None,
    ):
        cfg = cfg if cfg is not None else PlannerEnvConfig()
        if not isinstance(cfg, PlannerEnvConfig):
            raise InputError(f"PlannerVecEnv: cfg must be a PlannerEnvConfig, got {cfg!r}")
        self.cfg = cfg
        self.device = torch.device(cfg.env.device)
        if buffer is None:
            pool = pool if pool is not None else load_pool(cfg.env)
            buffer = ScenarioBuffer.from_pool(pool, cfg.buffer_capacity)
        elif pool is not None:
            raise InputError("PlannerVecEnv: give a pool or a buffer, not both")
        self.buffer = buffer
        self.num_envs = cfg.env.num_envs
        self.meta = cfg.action_kind is ActionKind.META
        self.num_actions = 1 if self.meta else 2
        self.traffic = cfg.env.traffic_mode
        self.sim_config = engine.SimConfig(cfg.action_kind)
        sc = buffer.scenarios
        window = sc.num_steps - 1 - sc.t_now
        reactive = self.traffic is TrafficMode.IDM  # IDM traffic needs no logged future
        if cfg.horizon is not None and cfg.horizon > window and not reactive:
            raise InputError(
                f"PlannerVecEnv: horizon {cfg.horizon} is past the scenarios' logged future "
                f"({window} steps)"
            )
        self.max_episode_length = cfg.horizon if cfg.horizon is not None else window
        self.rules = DriveRules(cfg.decision_period, cfg.end_on_offroad, cfg.reward)
        """The drive core's rules (:mod:`marl_edit.env.drive`) of ``cfg``."""
        if not isinstance(record, RecordingPolicy):
            raise InputError(f"PlannerVecEnv: record must be a RecordingPolicy, got {record!r}")
        self.recorder = None
        """Writes the finished drives that ``record`` keeps into ``record_dir`` (default
        ``recordings/planner-vec-env/<timestamp>/``; a drive is a recording with no edits);
        None if OFF."""
        if record.mode is not RecordMode.OFF:
            folder = (
                record_dir
                if record_dir is not None
                else default_folder("planner-vec-env", timestamp())
            )
            meta = {
                "source": "planner buffer",
                "config_hash": config_hash(cfg),
                "planner": "trained policy",
                "job": "planner-vec-env",
                "traffic": self.traffic.value,
            }
            self.recorder = EpisodeWriter(record, folder, meta=meta, edit_config=cfg.env.edits)
        self.episodes_finished = 0
        """Drives finished since construction (the recordings' episode numbers)."""
        self.reset(cfg.env.seed)

    # ------------------------------------------------------------------------------ episodes
    def reset(self, seed: int | None = None) -> TensorDict:
        """Start B new drives on buffer draws (``seed`` re-seeds the draws' generator; None
        keeps it going); returns :meth:`get_observations`."""
        if seed is not None:
            self.generator = torch.Generator().manual_seed(seed)
        elif not hasattr(self, "generator"):
            self.generator = torch.Generator().manual_seed(self.cfg.env.seed)
        with _mode():
            self.state = engine.reset(
                self.buffer.sample(self.generator, self.num_envs),
                self.sim_config,
                traffic=self.traffic,
                horizon=self.max_episode_length,
            )
            self.episode_length_buf = torch.zeros(
                self.num_envs, dtype=torch.long, device=self.device
            )
            self.reset_mask = torch.ones(self.num_envs, dtype=torch.bool, device=self.device)
            self._traces = (
                DriveTraces(self.state, keep_ended=True) if self.recorder is not None else None
            )
        self._obs = None
        return self.get_observations()

    def sim_observation(self) -> Observation:
        """The planner-protocol :class:`~marl_edit.sim.planner.Observation` of the current step
        (``engine.observe(self.state)``: what a planner-protocol driver acts on)."""
        return engine.observe(self.state)

    def get_observations(self) -> TensorDict:
        """``"policy"`` [B, V*F] float32 and ``"kinematics"`` [B, V, F] float32 of the current
        step; never written in place afterwards."""
        if self._obs is None:
            with _mode():
                kin = engine.observe(self.state).kinematics.to(torch.float32)
                self._obs = {KINEMATICS_KEY: kin, POLICY_GROUP: kin.reshape(self.num_envs, -1)}
        out = {k: _out(v) for k, v in self._obs.items()}
        return TensorDict(out, batch_size=[self.num_envs], device=self.device)

    # ------------------------------------------------------------------------------ step
    def step(self, actions: torch.Tensor) -> tuple[TensorDict, torch.Tensor, torch.Tensor, dict]:
        """One decision of every drive: ``decision_period`` 0.1 s steps. ``actions`` [B, 2]
        (accel [m/s^2], steer [rad], clipped to highway-env's ranges and held for the period) or
        [B, 1] meta-action indices (applied at the first step, IDLE at the others, as highway-env
        applies one meta-action per policy step) -> (observations, rewards [B] float32, dones
        [B] long, extras with ``"time_outs"`` [B] bool and ``"log"``). Non-finite actions raise.

        A drive that ends inside the period ends there: its reward is the sum over its steps up
        to the end, divided by the period; the later steps of the period do not count, and it
        restarts at the end of the period."""
        if actions.shape != (self.num_envs, self.num_actions):
            raise InputError(
                f"PlannerVecEnv.step: actions must be [{self.num_envs}, {self.num_actions}], "
                f"got {tuple(actions.shape)}"
            )
        with _mode():
            act = actions.to(self.device)
            if not bool(torch.isfinite(act).all()):
                raise InputError("PlannerVecEnv.step: actions must be finite")
            if self.meta:  # a float index column: rounded, clipped to the 5 meta-actions
                act = act.round().clamp(0, NUM_META - 1).long().view(-1)
            d = decide(
                self.state, act, self.episode_length_buf, self.rules, traces=self._traces, log=True
            )
            ended, state = d.done, d.state
            if self._traces is not None and self._traces.ended:
                self._record(state, self._traces.ended)
                self._traces.ended.clear()
            n = int(ended.sum())
            self.episodes_finished += n
            self.reset_mask = ended
            if n:
                draw = torch.zeros(self.num_envs, dtype=torch.long)
                draw[ended.cpu()] = self.buffer.draw(self.generator, n)
                state = engine.reset_where(
                    state, ended, self.buffer.rows(draw), traffic=self.traffic
                )
                if self._traces is not None:
                    self._traces.restarted(ended, state)
            self.state = state
            self.episode_length_buf = torch.where(ended, 0, d.length)
            self._obs = None
            obs = self.get_observations()
            extras = {
                "time_outs": _out(d.time_out),
                "log": {k: _out(v) for k, v in d.log.items()},
            }
            return obs, _out(d.reward.to(torch.float32)), _out(ended.long()), extras

    def _record(self, state, ended: list[tuple[int, Rollout]]) -> None:
        """Hand the drives that ended in this decision ((row, drive) in the order they ended;
        ``state`` before the restart) to the recorder, as episodes without edits."""
        for k, (b, drive) in enumerate(ended):
            base = state.scenario.index([b])
            ids = base.scenario_id
            log = EditLog(ids[0] if ids else f"buffer-row-{b}")
            self.recorder.finished(
                self.episodes_finished + k, base, log, drive=drive, meta={"row": str(b)}
            )
