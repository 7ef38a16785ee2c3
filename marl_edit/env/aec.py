"""The PettingZoo AEC view of one editing episode followed by one closed-loop drive (B = 1).

    from marl_edit.env import EnvConfig, PlannerPolicy, aec_env
    from marl_edit.planners import IDMPlanner
    env = aec_env(EnvConfig(pool="highway", pool_size=8))
    policy = PlannerPolicy(IDMPlanner(), env)          # a frozen planner as an AEC policy
    env.reset(seed=0)
    for agent in env.agent_iter():
        obs, reward, terminated, truncated, info = env.last()
        if terminated or truncated:
            action = None
        elif agent == "planner":
            action = policy(obs)
        else:
            action = env.action_space(agent).sample(info["action_mask"])
        env.step(action)

Turn order (DESIGN.md, "Multi-agent shape"): the ``editor`` acts once per edit, through one
:class:`~marl_edit.env.core.EditorCore` with B = 1, until it plays Terminate or has made
L_max edits. The core scores the edited scene (plausibility, feasibility, common sense, risk) but
never drives it here: its ``RewardConfig.use_collision`` is switched off, it is built without a
planner, and the drive is this env's own. The ``planner`` then acts once per 0.1 s: one decision
of the drive core (:func:`marl_edit.env.drive.decide`, ``decision_period`` 1, no end off road)
on the edited scenario from :func:`marl_edit.sim.engine.reset`, the other agents moving in the
config's traffic mode (``EnvConfig.traffic_mode``), until the horizon (the end of the logged
window) or its first collision. Then both agents are done: the editor ``terminated``; the
planner ``terminated`` on a collision, ``truncated`` at the horizon (the drive core's time-out).

Spaces (the same objects on every call):

- editor action: :func:`marl_edit.edits.action.gym_space` (``meta``, ``agent``, ``params``),
  decoded by :func:`~marl_edit.edits.action.from_dict` (a malformed action is a rejected edit,
  never an error); its ``info["action_mask"]`` is the masked-sampling dict
  ``{"meta": int8 [5], "agent": int8 [N], "params": None}`` that ``Dict.sample`` takes;
- editor observation: a ``Dict`` of the core's observation without the batch dimension
  (:meth:`EditorCore.observation`): float32 ``Box`` es, bool fields (validity, action masks) as
  ``MultiBinary``, ``edit_count`` / ``t_now`` as float32 Box (1,);
- planner action: ``Box(2)`` (acceleration [m/s^2], steering [rad]) with highway-env's
  ``ContinuousAction`` ranges, clipped to them; a non-finite action raises ``ValueError``. With
  a META frozen planner, ``Discrete(5)``: highway-env's DiscreteMetaAction index (0 LANE_LEFT,
  1 IDLE, 2 LANE_RIGHT, 3 FASTER, 4 SLOWER), tracked by its controllers;
- planner observation: ``Dict(kinematics=Box(-1, 1, (V, F)))``, highway-env's ``Kinematics``
  table (normalised, clipped); all zeros before the drive starts. A Dict rather than a bare Box
  because PettingZoo's ``api_test`` compares every array observation with the first agent's
  (the editor's Dict) and fails on an array against a dict.

Rewards (every term also in ``infos[agent]["terms"]``):

- editor, per edit: plausibility + feasibility + commonsense of the core's step (its risk term,
  on the finishing edit, is held back); at the end of the drive: risk (the core's, from the
  finishing edit) + collision = ``w_col`` x [the planner collided at fault in the drive]
  (0 when ``RewardConfig.use_collision`` is off);
- planner, per step, the drive core's reward (:mod:`marl_edit.env.drive`): highway-env's
  ``HighwayEnv._rewards`` without the right-lane term (:class:`~marl_edit.env.drive.DriveReward`;
  collision, high speed, on road).

``reset(seed)`` seeds the core's generator (base draws, edit seeds); the drive has no randomness.
A given seed and the same actions give identical observations, rewards and infos.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from pettingzoo import AECEnv

from marl_edit.edits.action import from_dict, gym_space
from marl_edit.edits.base import Reason
from marl_edit.edits.log import EditLog
from marl_edit.env.config import EnvConfig
from marl_edit.env.core import EDIT_INDEX_BITS, EditorCore, scene_observation
from marl_edit.env.drive import (
    MAX_ACCEL,
    MAX_STEER,
    NUM_META,
    DriveReward,
    DriveRules,
    DriveTraces,
    decide,
)
from marl_edit.env.pool import Pool
from marl_edit.env.recording import episode_writer
from marl_edit.errors import InputError
from marl_edit.record.policy import RecordingPolicy
from marl_edit.scenario import Scenario
from marl_edit.sim import engine
from marl_edit.sim.planner import ActionKind, Observation, Planner
from marl_edit.sim.rollout import Rollout

EDITOR = "editor"
PLANNER = "planner"
AGENTS = (EDITOR, PLANNER)
EDIT_TERMS = ("plausibility", "feasibility", "commonsense")
"""The core's per-edit terms, paid to the editor when it acts."""
FINAL_TERMS = ("risk", "collision")
"""The editor's terms paid when the drive ends."""


def _numpy(t: torch.Tensor) -> np.ndarray:
    """One row of a core observation tensor (batch dimension dropped): bool -> int8, else
    float32; scalars become shape (1,)."""
    x = t[0].detach().cpu()
    x = x.reshape(1) if x.dim() == 0 else x
    return x.numpy().astype(np.int8 if x.dtype == torch.bool else np.float32)


def _space(x: np.ndarray) -> gym.Space:
    if x.dtype == np.int8:
        return gym.spaces.MultiBinary(list(x.shape))
    return gym.spaces.Box(-np.inf, np.inf, x.shape, dtype=np.float32)


class EditPlannerAEC(AECEnv):
    """Editor then planner, one episode at a time (module docstring).

    ``planner``: the frozen planner of this env, kept as :attr:`planner` for
    :meth:`frozen_policy`; it never acts by itself (the ``planner`` agent's actions come
    through :meth:`step`). ``pool`` shares a loaded pool (as :class:`EditorCore` does).
    """

    metadata = {"name": "marl_edit_aec_v0", "render_modes": [], "is_parallelizable": False}

    def __init__(
        self,
        config: EnvConfig | None = None,
        planner: Planner | None = None,
        *,
        pool: Pool | None = None,
        drive_reward: DriveReward = DriveReward(),
        record: RecordingPolicy = RecordingPolicy(),
        record_dir: str | Path | None = None,
    ):
        super().__init__()
        cfg = config if config is not None else EnvConfig()
        self.user_config = cfg
        """The config as given (its ``reward.use_collision`` / ``w_col`` score the drive)."""
        self.config = dataclasses.replace(
            cfg, num_envs=1, reward=dataclasses.replace(cfg.reward, use_collision=False)
        )
        """The core's config: B = 1, no closed-loop rollout inside the core."""
        self.planner = planner
        self.drive_reward = drive_reward
        self.rules = DriveRules(reward=drive_reward)
        """The drive core's rules: one 0.1 s step per planner action, no end off road."""
        kind = ActionKind(planner.action_kind) if planner is not None else ActionKind.CONTINUOUS
        self.sim_config = engine.SimConfig(kind)
        """The drive's engine settings: the frozen planner's action kind (CONTINUOUS without
        one)."""
        self.core = EditorCore(self.config, pool=pool)
        self.render_mode = None
        self.possible_agents = list(AGENTS)
        obs = {k: _numpy(v) for k, v in self.core.observation().items()}
        self.num_slots = obs["agent_mask"].shape[0]
        v, f = self.sim_config.obs_config.vehicles_count, len(self.sim_config.obs_config.features)
        self._observation_spaces = {
            EDITOR: gym.spaces.Dict({k: _space(x) for k, x in obs.items()}),
            PLANNER: gym.spaces.Dict(
                {"kinematics": gym.spaces.Box(-1.0, 1.0, (v, f), dtype=np.float32)}
            ),
        }
        self._action_spaces = {
            EDITOR: gym_space(self.num_slots),
            PLANNER: gym.spaces.Discrete(NUM_META)
            if kind is ActionKind.META
            else gym.spaces.Box(
                np.array([-MAX_ACCEL, -MAX_STEER], dtype=np.float32),
                np.array([MAX_ACCEL, MAX_STEER], dtype=np.float32),
                dtype=np.float32,
            ),
        }
        self.drive_id = 0
        """Counts drives started since construction (a policy resets its planner on a change)."""
        self.recorder = episode_writer(
            self.core,
            record,
            record_dir,
            job="aec",
            planner=type(planner).__name__ if planner is not None else "external",
        )
        """Writes the episodes that ``record`` keeps (:mod:`marl_edit.env.recording`) into
        ``record_dir`` (default ``recordings/aec/<timestamp>/``); None if OFF."""
        self.episodes_finished = 0
        """Episodes whose drive ended since construction (the recordings' episode numbers)."""
        self.last_recording: Path | None = None
        """The file of the last episode recorded."""
        self.reset()

    # ------------------------------------------------------------------------------ spaces
    def observation_space(self, agent: str) -> gym.Space:
        return self._observation_spaces[agent]

    def action_space(self, agent: str) -> gym.Space:
        return self._action_spaces[agent]

    # ------------------------------------------------------------------------------ episode
    def reset(self, seed: int | None = None, options: dict | None = None) -> None:
        """Start a new episode: the core draws a base scenario (re-seeded by ``seed``).

        ``options={"base_index": i, "episode_seed": s}`` starts that episode instead of a drawn
        one (pool index and episode seed as the core's :class:`StepResult` reports them): the
        episode of any row of an :class:`~marl_edit.env.vec_env.EditorVecEnv` run, again alone.
        Other option keys are ignored.
        """
        given = {}  # other keys are ignored (PettingZoo's api_test passes its own)
        if options and ("base_index" in options or "episode_seed" in options):
            if not ("base_index" in options and "episode_seed" in options):
                raise InputError("EditPlannerAEC.reset: options need base_index and episode_seed")
            given = {k: torch.tensor([options[k]]) for k in ("base_index", "episode_seed")}
        self.core.reset(seed, **given)
        self.agents = list(AGENTS)
        self.rewards = {a: 0.0 for a in self.agents}
        self._cumulative_rewards = {a: 0.0 for a in self.agents}
        self.terminations = {a: False for a in self.agents}
        self.truncations = {a: False for a in self.agents}
        self.agent_selection = EDITOR
        self.phase = "edit"
        self.edit_count = 0
        self.sim_state: engine.SimState | None = None
        self.final_scenario: Scenario | None = None
        """The edited scene of the episode (set when the editor finishes)."""
        self.edit_log: EditLog | None = None
        """Its edit log (with ``keep_logs``)."""
        self._final: dict[str, Any] = {}
        self._editor_obs = self._to_numpy(self.core.observation())
        self._scenes = [self.core.scenario]
        shape = self._observation_spaces[PLANNER]["kinematics"].shape
        self._planner_obs: np.ndarray | None = np.zeros(shape, dtype=np.float32)
        self.infos = {EDITOR: self._editor_info({}), PLANNER: {}}

    def _to_numpy(self, obs: dict[str, torch.Tensor]) -> dict[str, np.ndarray]:
        return {k: _numpy(v) for k, v in obs.items()}

    def _editor_info(self, extra: dict) -> dict:
        o = self._editor_obs
        mask = {"meta": o["meta_mask"].copy(), "agent": o["agent_mask"].copy(), "params": None}
        return {**extra, "edit_count": self.edit_count, "action_mask": mask}

    def observe(self, agent: str):
        if agent == EDITOR:
            return {k: v.copy() for k, v in self._editor_obs.items()}
        if self._planner_obs is None:
            kin = engine.observe(self.sim_state).kinematics[0]
            self._planner_obs = kin.detach().cpu().numpy().astype(np.float32)
        return {"kinematics": self._planner_obs.copy()}

    def sim_observation(self) -> Observation:
        """The planner-protocol :class:`~marl_edit.sim.planner.Observation` of the current drive
        step (what :class:`PlannerPolicy` hands its planner)."""
        if self.sim_state is None:
            raise RuntimeError("EditPlannerAEC.sim_observation: no drive has started")
        return engine.observe(self.sim_state)

    def frozen_policy(self) -> PlannerPolicy:
        """:class:`PlannerPolicy` of :attr:`planner` (the planner given to the env)."""
        if self.planner is None:
            raise RuntimeError("EditPlannerAEC.frozen_policy: the env was built without a planner")
        return PlannerPolicy(self.planner, self)

    def step(self, action) -> None:
        agent = self.agent_selection
        if self.terminations[agent] or self.truncations[agent]:
            self._was_dead_step(action)
            return
        self._cumulative_rewards[agent] = 0.0
        self.rewards = {a: 0.0 for a in self.agents}
        if agent == EDITOR:
            self._edit(action)
        else:
            self._drive(action)
        self._accumulate_rewards()

    # ------------------------------------------------------------------------------ phases
    def _edit(self, action) -> None:
        if not isinstance(action, dict):
            action = {}
        out = self.core.step(from_dict(action, self.num_slots))
        self.edit_count += 1
        if self.recorder is not None:  # the scenes a recording shows (no replay needed)
            self._scenes.append(out.final_scenario if bool(out.done[0]) else self.core.scenario)
        terms = {k: float(out.terms[k][0]) for k in EDIT_TERMS}
        self.rewards[EDITOR] = float(sum(terms.values()))
        info = {
            "terms": terms,
            "reason": Reason(int(out.reason[0])).name,
            "accepted": bool(out.accepted[0]),
        }
        if not bool(out.done[0]):
            self._editor_obs = self._to_numpy(self.core.observation())
            self.infos[EDITOR] = self._editor_info(info)
            return
        # The editor is done: keep its scene and risk, then drive it (the core drew a new base).
        final = out.final_scenario
        self.final_scenario = final
        self.edit_log = out.finished_logs.get(0)
        self._final = {
            "risk": float(out.terms["risk"][0]),
            "n_safe": int(out.n_safe[0]),
            "n_safe_base": int(out.n_safe_base[0]),
            "terminated": bool(out.terminated[0]),
            "time_out": bool(out.time_out[0]),
        }
        info.update(finished=True, time_out=self._final["time_out"])
        self._editor_obs = self._to_numpy(
            scene_observation(
                final,
                self.config.edits.enabled,
                torch.full((final.batch_size,), self.edit_count, dtype=torch.long),
            )
        )
        self.infos[EDITOR] = self._editor_info(info)
        with torch.no_grad():
            self.sim_state = engine.reset(final, self.sim_config, traffic=self.config.traffic_mode)
        self._base_index = int(out.base_index[0])
        self._episode_seed = int(out.seed[0]) >> EDIT_INDEX_BITS
        self._traces = DriveTraces(self.sim_state)
        self.drive_id += 1
        self._planner_obs = None
        self.phase = "drive"
        self.infos[PLANNER] = {"step": 0}
        self.agent_selection = PLANNER

    def _planner_action(self, action) -> torch.Tensor:
        """The drive core's action: [1, 2] (accel, steer: float64, the core clips it) or [1]
        (a meta-action index)."""
        space = self._action_spaces[PLANNER]
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if isinstance(space, gym.spaces.Discrete):
            if (
                a.shape != (1,)
                or not np.isfinite(a[0])
                or a[0] != round(a[0])
                or not 0 <= a[0] < space.n
            ):
                raise ValueError(
                    f"EditPlannerAEC: planner action must be a meta-action index in "
                    f"0..{space.n - 1}, got {action!r}"
                )
            return torch.tensor([int(a[0])], dtype=torch.long)
        if a.shape != (2,) or not np.all(np.isfinite(a)):
            raise ValueError(f"EditPlannerAEC: planner action must be 2 finite numbers, got {a}")
        return torch.tensor(a[None])

    def _drive(self, action) -> None:
        act = self._planner_action(action)
        state = self.sim_state
        with torch.no_grad():
            d = decide(state, act, state.step, self.rules, traces=self._traces)
        self.sim_state = state = d.state
        self._planner_obs = None
        self.rewards[PLANNER] = float(d.reward[0])
        self.infos[PLANNER] = {
            "terms": {k: float(v[0]) for k, v in d.terms.items()},
            "step": int(state.step[0]),
            "collided": bool(d.collision[0]),
            "offroad": bool(d.offroad[0]),
        }
        if bool(d.done[0]):
            self._finish(state)

    def _finish(self, state: engine.SimState) -> None:
        """The drive ended: pay the editor's final terms, end both agents."""
        rc = self.user_config.reward
        _, at_fault = engine.contacts(state)
        collided, at_fault = bool(state.collided[0]), bool(at_fault[0])
        collision = rc.w_col * float(at_fault) if rc.use_collision else 0.0
        terms = {"risk": self._final["risk"], "collision": collision}
        self.rewards[EDITOR] = terms["risk"] + terms["collision"]
        if self.edit_log is not None and self.edit_log.records:  # the drive's term, as the core's
            last = self.edit_log.records[-1]
            rewards = {**last.rewards, "collision": collision}
            records = (*self.edit_log.records[:-1], dataclasses.replace(last, rewards=rewards))
            self.edit_log = dataclasses.replace(self.edit_log, records=records)
        self.infos[EDITOR] = self._editor_info(
            {
                "terms": terms,
                "final": True,
                "collided": collided,
                "at_fault": at_fault,
                "drive_steps": int(state.step[0]),
                **{k: v for k, v in self._final.items() if k != "risk"},
            }
        )
        self.terminations = {EDITOR: True, PLANNER: collided}
        self.truncations = {EDITOR: False, PLANNER: not collided}
        self.phase = "done"
        self.agent_selection = EDITOR
        if self.recorder is not None and self.edit_log is not None:
            base = self.core.pool.scenarios.index([self._base_index])
            self.last_recording = self.recorder.finished(
                self.episodes_finished,
                base,
                self.edit_log,
                base_index=self._base_index,
                final=self.final_scenario,
                drive=self.drive_rollout(),
                meta={"seed": str(self._episode_seed)},
                scenes=self._scenes,
            )
        self.episodes_finished += 1

    def drive_rollout(self) -> Rollout:
        """The drive so far as a :class:`~marl_edit.sim.rollout.Rollout` (B = 1, H = the steps
        driven): what :func:`~marl_edit.sim.rollout.rollout` returns for a drive of that length."""
        if self.sim_state is None:
            raise RuntimeError("EditPlannerAEC.drive_rollout: no drive has started")
        return self._traces.rollout(0, self.sim_state)

    def close(self) -> None:
        pass


class PlannerPolicy:
    """A planner-protocol object as an AEC policy for the ``planner`` agent of ``env``:
    ``policy(obs) -> action`` calls ``planner.act`` on :meth:`EditPlannerAEC.sim_observation`
    (the Kinematics ``obs`` itself is not read), resetting the planner when a new drive starts.
    Its action is the agent's: (accel, steer) of a CONTINUOUS planner, the meta-action index of
    a META one (the env's action space follows its frozen planner's kind)."""

    def __init__(self, planner: Planner, env: EditPlannerAEC):
        kind = ActionKind(planner.action_kind)
        if kind is not env.sim_config.action_kind:
            raise ValueError(
                f"PlannerPolicy: the planner acts {kind.value}, the env's planner agent "
                f"{env.sim_config.action_kind.value}"
            )
        self.planner = planner
        self.env = env
        self._drive = -1

    def __call__(self, obs=None) -> np.ndarray:
        env = self.env
        with torch.no_grad():
            if env.drive_id != self._drive:
                self.planner.reset(env.sim_state.scenario, env.sim_state.geometry)
                self._drive = env.drive_id
            act = self.planner.act(env.sim_observation())
        if env.sim_config.action_kind is ActionKind.META:
            return np.int64(act.reshape(-1)[0].item())
        return act[0].detach().cpu().numpy().astype(np.float32).reshape(2)


def aec_env(
    config: EnvConfig | None = None,
    planner: Planner | None = None,
    *,
    pool: Pool | None = None,
    record: RecordingPolicy = RecordingPolicy(),
    record_dir: str | Path | None = None,
) -> EditPlannerAEC:
    """The PettingZoo AEC env of ``config`` (B = 1 whatever ``num_envs`` says); ``planner`` is
    the env's frozen planner (:meth:`EditPlannerAEC.frozen_policy`); ``pool`` a loaded pool to
    share; ``record`` / ``record_dir`` which episodes are written as recordings, and where."""
    return EditPlannerAEC(config, planner, pool=pool, record=record, record_dir=record_dir)
