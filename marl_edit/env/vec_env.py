"""The editor's rsl-rl view: :class:`EditorVecEnv`, an ``rsl_rl.env.VecEnv`` over one
:class:`~marl_edit.env.core.EditorCore`.

    from rsl_rl.runners import OnPolicyRunner
    env = EditorVecEnv(EnvConfig(pool="highway", num_envs=256), IDMPlanner())
    train_cfg = {..., "obs_groups": OBS_GROUPS}   # actor and critic both read "policy"
    OnPolicyRunner(env, train_cfg, log_dir=None).learn(100)

The view adds no rules: ``step`` decodes the flat hybrid action ``[B, 2 + P]``
(:func:`~marl_edit.edits.action.from_flat`), steps the core once and reshapes its
:class:`~marl_edit.env.core.StepResult` into rsl-rl's ``(obs, rewards, dones, extras)``.
Driving a core directly with ``from_flat`` of the same actions gives the same rewards and
observations.

Observations (a ``TensorDict`` with batch size [B]):

- ``"policy"`` [B, D] float32: every tensor of :meth:`EditorCore.observation` in the order of
  :data:`POLICY_KEYS`, cast to float32 (masks as 0 / 1, ``agent_type`` as its integer code) and
  flattened per env, then concatenated. rsl-rl's default ``MLPModel`` (and its empirical
  normaliser) reads only this group; with ``N`` agent slots, ``T`` steps, ``L`` lanes of ``P``
  points and ``R`` region slots, D = N*T*5 + N*3 + L*P*3 + L + R*6 + 5 + N + 2.
- the core's own keys (``agent_xy`` [B, N, T, 2], ..., see :meth:`EditorCore.observation`) with
  their dtypes: floats float32, masks bool, ``agent_type`` / ``edit_count`` / ``t_now`` long;
  for structured (non-MLP) models.

Extras: ``"time_outs"`` [B] bool is all False: rsl-rl's PPO bootstraps a time-out with
gamma * V(s), but the editor's episode really ends at L_max edits (the final scenario is scored
at that step and nothing follows), so no step of it is a cut-off. The L_max ends are reported
in the log (``episode/time_out``).
``"log"`` maps names to 0-dim float32 tensors (rsl-rl's logger averages each key over the steps
of an iteration and skips steps where a key is absent):

- ``reward/<term>`` for each term of :data:`~marl_edit.env.core.TERMS` and ``reward/total``:
  the per-edit terms (plausibility, feasibility, commonsense) and the total are means over all
  B rows; the episode-end terms (risk, collision) are means over the rows that finished this
  step (absent when none did);
- over the finished rows (absent when none finished): ``episode/time_out`` (share that timed
  out), ``episode/n_safe`` (mean safe anchors of the final scenario) and ``episode/solvable``
  (share with n_safe > 0), both with ``use_risk``; ``episode/collision`` and
  ``episode/collision_at_fault`` (planner collision rates in the final rollout, invalid drives
  counting as no collision) and ``episode/invalid`` (share of invalid drives: the planner
  failed, ``StepResult.invalid``), with ``use_collision``;
- ``accept/<op>`` (acceptance rate among the rows that chose that operation this step, absent
  if none did; ``op`` = :class:`~marl_edit.edits.base.Op` name in lower case),
  ``accept/all`` (over all rows) and ``action/invalid_meta`` (share of rows whose meta column
  decoded to no operation);
- ``action/op_<op>``: the share of rows choosing each operation this step (the edit-type
  histogram).
"""

from __future__ import annotations

from pathlib import Path

import torch
from rsl_rl.env import VecEnv
from tensordict import TensorDict

from marl_edit.edits.action import NUM_OPS, NUM_PARAMS, from_flat
from marl_edit.edits.base import Op
from marl_edit.env.config import EnvConfig
from marl_edit.env.core import EDIT_INDEX_BITS, TERMS, EditorCore, StepResult
from marl_edit.env.pool import Pool
from marl_edit.env.recording import episode_writer
from marl_edit.errors import InputError
from marl_edit.models.polylines import OBSERVATION_KEYS
from marl_edit.record.episode import rollout_row
from marl_edit.record.policy import RecordingPolicy
from marl_edit.scenario import Scenario
from marl_edit.sim.planner import Planner

POLICY_KEYS = OBSERVATION_KEYS
"""The core's observation keys, in the order they are flattened into ``"policy"``."""
POLICY_GROUP = "policy"
OBS_GROUPS = {"actor": [POLICY_GROUP], "critic": [POLICY_GROUP]}
"""``obs_groups`` of an rsl-rl train config for the flat MLP actor and critic (copy it: rsl-rl
writes the resolved groups back into the config)."""
EPISODE_END_TERMS = ("risk", "collision")
"""Reward terms paid only on finishing rows (logged as means over those rows)."""


class EditorVecEnv(VecEnv):
    """rsl-rl ``VecEnv`` over one :class:`EditorCore` (module docstring).

    Build it from ``cfg`` and a frozen ``planner`` (optionally sharing a loaded ``pool``), or
    wrap a prebuilt ``core``.

    Attributes: ``num_envs`` (B), ``num_actions`` (2 + :data:`NUM_PARAMS`: the flat hybrid
    action), ``max_episode_length`` (``cfg.max_edits``), ``episode_length_buf`` ([B] long: edits
    made so far in each env's episode, 0 after a reset), ``device`` and ``cfg`` (the
    :class:`EnvConfig`).
    """

    def __init__(
        self,
        cfg: EnvConfig | None = None,
        planner: Planner | None = None,
        *,
        core: EditorCore | None = None,
        pool: Pool | None = None,
        record: RecordingPolicy = RecordingPolicy(),
        record_dir: str | Path | None = None,
    ):
        if core is None:
            if cfg is None or planner is None:
                raise InputError("EditorVecEnv: give cfg and planner, or a prebuilt core")
            core = EditorCore(cfg, planner, pool=pool)
        elif cfg is not None or planner is not None or pool is not None:
            raise InputError("EditorVecEnv: give either a core or cfg / planner / pool, not both")
        if not isinstance(core, EditorCore):
            raise InputError(f"EditorVecEnv: core must be an EditorCore, got {type(core).__name__}")
        self.core = core
        self.cfg = core.cfg
        self.num_envs = core.num_envs
        self.num_actions = 2 + NUM_PARAMS
        self.max_episode_length = core.cfg.max_edits
        self.device = core.device
        self.recorder = episode_writer(core, record, record_dir, job="editor-vec-env")
        """Writes the finished episodes that ``record`` keeps (:mod:`marl_edit.env.recording`)
        into ``record_dir`` (default ``recordings/editor-vec-env/<timestamp>/``); None if OFF."""
        self.episodes_finished = 0
        """Episodes finished since construction (the recordings' episode numbers)."""
        self.last_recordings: dict[int, Path] = {}
        """Row -> the recording of the episode it finished in the last step (kept ones)."""
        self.last_result: StepResult | None = None
        """The core's :class:`~marl_edit.env.core.StepResult` of the last step (every term, the
        finished rows' final scenarios and edit logs); None before the first step."""
        self._scenes = _SceneHistory(core) if self.recorder is not None else None
        """The scenes of the running episodes, for the recordings (None: nothing recorded)."""

    @property
    def episode_length_buf(self) -> torch.Tensor:
        """Edits made so far in each env's episode ([B] long; the core's ``edit_count``)."""
        return self.core.edit_count

    @episode_length_buf.setter
    def episode_length_buf(self, value: torch.Tensor) -> None:
        """Set the edit counters (rsl-rl's ``init_at_random_ep_len``): the running episodes then
        time out after ``max_edits - value`` more edits. Values must lie in [0, max_edits)."""
        value = torch.as_tensor(value, device=self.device)
        if value.shape != (self.num_envs,):
            raise InputError(
                f"EditorVecEnv.episode_length_buf must have shape [{self.num_envs}], "
                f"got {tuple(value.shape)}"
            )
        if value.is_floating_point() or bool(
            ((value < 0) | (value >= self.max_episode_length)).any()
        ):
            raise InputError(
                f"EditorVecEnv.episode_length_buf must be integers in [0, {self.max_episode_length})"
            )
        self.core.edit_count = value.to(torch.long).clone()

    # ------------------------------------------------------------------------------ observations
    def reset(self, seed: int | None = None) -> TensorDict:
        """Start B new episodes (:meth:`EditorCore.reset`); returns :meth:`get_observations`."""
        self.core.reset(seed)
        if self._scenes is not None:
            self._scenes.restart()
        return self.get_observations()

    def get_observations(self) -> TensorDict:
        """The core's observation as a TensorDict: ``"policy"`` [B, D] float32 plus the core's
        keys (module docstring). Fresh tensors or the core's immutable state: never written in
        place afterwards."""
        obs = self.core.observation()
        B = self.num_envs
        flat = torch.cat([obs[k].reshape(B, -1).to(torch.float32) for k in POLICY_KEYS], 1)
        out = {k: v.float() if v.is_floating_point() else v for k, v in obs.items()}
        out[POLICY_GROUP] = flat
        return TensorDict(out, batch_size=[B], device=self.device)

    # ------------------------------------------------------------------------------ step
    def step(self, actions: torch.Tensor) -> tuple[TensorDict, torch.Tensor, torch.Tensor, dict]:
        """One edit per env. ``actions`` [B, 2 + P] (the flat hybrid action) -> (observations,
        rewards [B] float32, dones [B] long (1 where the episode ended; the env was reset),
        extras with ``"time_outs"`` [B] bool (all False: every end is a true end) and ``"log"``)."""
        if actions.dim() != 2 or actions.shape[0] != self.num_envs:
            raise InputError(
                f"EditorVecEnv.step: actions must be [{self.num_envs}, {self.num_actions}], "
                f"got {tuple(actions.shape)}"
            )
        action = from_flat(actions.to(self.device), self.cfg.max_agents)
        if self._scenes is not None:
            self._scenes.before_step()
        res = self.core.step(action)
        self.last_result = res
        self._record(res)
        no_cut = torch.zeros_like(res.time_out)  # L_max is a true end (module docstring)
        extras = {"time_outs": no_cut, "log": self.log_of(res, action.meta)}
        return self.get_observations(), res.reward.to(torch.float32), res.done.long(), extras

    def _record(self, res: StepResult) -> None:
        """Hand each finished episode to the recorder (in row order), count them."""
        rows = res.finished.tolist()
        self.last_recordings = {}
        if self.recorder is not None:
            pool = self.core.pool
            for k, b in enumerate(rows):
                index = int(res.base_index[b])
                drive = None if res.final_rollout is None else rollout_row(res.final_rollout, k)
                final = res.final_scenario.index([k])
                collided = None if drive is None else bool(drive.collided[0])
                scenes = None
                if self.recorder.policy.should_record(self.episodes_finished + k, collided):
                    scenes = self._scenes.of_row(b, final)
                path = self.recorder.finished(
                    self.episodes_finished + k,
                    pool.scenarios.index([index]),
                    res.finished_logs[b],
                    base_index=index,
                    final=final,
                    drive=drive,
                    meta={"seed": str(int(res.seed[b]) >> EDIT_INDEX_BITS), "row": str(b)},
                    scenes=scenes,
                )
                if path is not None:
                    self.last_recordings[b] = path
            self._scenes.after_step(rows)
        self.episodes_finished += len(rows)

    def log_of(self, res: StepResult, meta: torch.Tensor) -> dict[str, torch.Tensor]:
        """The ``extras["log"]`` scalars of one step (module docstring); ``meta`` [B] is the
        decoded meta-action (-1 = none)."""
        rc = self.cfg.reward
        accepted = res.accepted.to(torch.float32)
        log = {f"reward/{k}": res.terms[k].mean() for k in TERMS if k not in EPISODE_END_TERMS}
        log["reward/total"] = res.reward.to(torch.float32).mean()

        # acceptance per operation: one bincount, one host read to drop unchosen operations
        valid = meta >= 0
        op = torch.where(valid, meta, NUM_OPS)
        chosen = torch.bincount(op, minlength=NUM_OPS + 1)[:NUM_OPS]
        ok = torch.bincount(op, weights=accepted, minlength=NUM_OPS + 1)[:NUM_OPS]
        rate = (ok / chosen.clamp(min=1)).to(torch.float32)
        share = (chosen / max(1, self.num_envs)).to(torch.float32)
        for o, n in zip(Op, chosen.tolist(), strict=True):
            log[f"action/op_{o.name.lower()}"] = share[int(o)]  # the edit-type histogram
            if n:
                log[f"accept/{o.name.lower()}"] = rate[int(o)]
        log["accept/all"] = accepted.mean()
        log["action/invalid_meta"] = (~valid).to(torch.float32).mean()

        done = res.finished
        if done.numel():
            for k in EPISODE_END_TERMS:
                log[f"reward/{k}"] = res.terms[k][done].mean()
            log["episode/time_out"] = res.time_out[done].to(torch.float32).mean()
            if rc.use_risk:
                n_safe = res.n_safe[done]
                log["episode/n_safe"] = n_safe.to(torch.float32).mean()
                log["episode/solvable"] = (n_safe > 0).to(torch.float32).mean()
            if rc.use_collision:
                log["episode/collision"] = res.collided[done].to(torch.float32).mean()
                log["episode/collision_at_fault"] = (
                    res.collided_at_fault[done].to(torch.float32).mean()
                )
                log["episode/invalid"] = res.invalid[done].to(torch.float32).mean()
        return log


class _SceneHistory:
    """The scenes each running episode of ``core`` went through (its base, then the scene after
    each edit), so a recording gets them as the episode made them instead of replaying its edit
    log (:func:`~marl_edit.record.episode.write_episode` with ``scenes``; the same tensors: the
    edits are batch invariant, ``marl_edit.edits.log``). Holds the core's batched scenario before
    each step since the oldest running episode began (the core never writes one in place).

    Where the core's scenario changed outside :meth:`EditorVecEnv.step` / ``reset`` (the core
    driven directly), the history no longer knows the episodes: :meth:`of_row` answers None
    (the recording replays the log) until the next reset."""

    def __init__(self, core: EditorCore):
        self.core = core
        self.restart()

    def restart(self) -> None:
        """Every row starts an episode now (after the core's reset)."""
        self.batches: list = []  # the core's scenario before step first + i
        self.first = 0
        self.began = [0] * self.core.num_envs  # the step each row's episode began at
        self.seen = self.core.scenario
        self.known = True

    def before_step(self) -> None:
        sc = self.core.scenario
        if sc is not self.seen:
            self.known = False
        self.batches.append(sc)

    def of_row(self, b: int, final: Scenario) -> list[Scenario] | None:
        """Row ``b``'s scenes (B = 1 each), its final scenario last; None if unknown."""
        if not self.known:
            return None
        start = self.began[b] - self.first
        return [sc.index([b]) for sc in self.batches[start:]] + [final]

    def after_step(self, finished: list[int]) -> None:
        """Rows ``finished`` start new episodes at the next step; drop what no row needs."""
        now = self.first + len(self.batches)
        for b in finished:
            self.began[b] = now
        drop = min(self.began) - self.first
        if drop > 0:
            del self.batches[:drop]
            self.first += drop
        self.seen = self.core.scenario
