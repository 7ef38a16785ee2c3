"""The batched editing core: B editor episodes over one pool of base scenarios, stepped at once.

One episode: a base scenario is drawn from the pool; the editor applies one edit per step
(:func:`~marl_edit.edits.apply.apply_edit`) until it plays Terminate or has made L_max edits;
then the edited scenario is scored. The same rules serve every view (editor VecEnv, planner
VecEnv, the AEC env with B = 1); this module holds only the tensor state and the rules.

Rewards per step and row (gamma = 1, nothing is discounted inside an episode), every term
reported separately in :attr:`StepResult.terms`:

    plausibility = w_plaus * R_plaus(edited scenario, edited / added agent)
                   on accepted Perturb / Add / Reconfigure rows (R_plaus in [0, 1]: the model's
                   score through its K-bin normaliser, :meth:`PlausibilityModel.reward`), else 0
    feasibility  = +r_ok if the edit was accepted, -r_bad if rejected, 0 for Terminate
    commonsense  = -w_commonsense * [a rule of ``add_agent.commonsense`` is violated]
                   on accepted Add rows, else 0
    risk         = w_risk * risk.reward(AnchorRisk(edited scenario))       on finishing rows
    collision    = w_col * [the planner collides at fault in a closed-loop ``sim.rollout`` of
                   the edited scenario] * [n_safe > 0, with ``col_if_solvable`` and the risk
                   model: an unavoidable crash earns nothing]
                   * (floor + (1 - floor) novelty_decay ** (failures of its cluster found
                   before in this run): :mod:`marl_edit.env.novelty`; 1 with the default
                   decay 1)                                                  on finishing rows
                   (0 on an *invalid* drive: the planner failed, a plug-in's exception, wrong
                   shape or non-finite action, and drove on braking; ``StepResult.invalid``)
    reward       = the sum of the terms

With ``EnvConfig.keep_solvable`` (the default) an accepted edit is scored by the risk model at
once and refused (``Reason.NO_SAFE_ANCHOR``, the row keeps its scenario, feasibility -r_bad) if
it leaves no safe anchor where the scene had one: the editor cannot make an unavoidable crash.

A row finishes when it plays Terminate (``terminated``) or when its edit counter reaches L_max
(``time_out``: L_max edits without Terminate). The finishing rows are gathered and scored in one
batched call each (risk, rollout); then they are replaced by fresh draws from the pool (auto
reset), after the StepResult has taken their results, final scenarios and edit logs.

Seeds: a CPU ``torch.Generator`` seeded by ``EnvConfig.seed`` (or ``reset(seed)``) draws, in
order, each episode's pool index and its 54-bit episode seed s. The seed of edit k (0-based) of
that episode is :func:`edit_seed`: f(s, k) = s * 2^8 + k (k < 256 = ``MAX_EDITS_LIMIT`` + 1),
distinct for every (episode, edit) and what the edit log stores, so ``edits.log.replay``
reproduces the episode from its base.
"""

from __future__ import annotations

import dataclasses

import torch

from marl_edit.edits import add_agent
from marl_edit.edits.action import HybridAction, action_mask
from marl_edit.edits.apply import apply_edit
from marl_edit.edits.base import EditResult, Op, Reason, scatter_rows
from marl_edit.edits.log import EditLog, records_of
from marl_edit.env.config import EnvConfig
from marl_edit.env.novelty import NoveltyArchive
from marl_edit.env.novelty import keys as novelty_keys
from marl_edit.env.pool import Pool, load_pool
from marl_edit.errors import InputError
from marl_edit.plausibility import load_default
from marl_edit.risk import AnchorRisk, RiskConfig
from marl_edit.risk import reward as risk_reward
from marl_edit.scenario import Scenario
from marl_edit.sim.planner import Planner
from marl_edit.sim.rollout import Rollout, rollout

EPISODE_SEED_BITS = 54
"""Episode seeds are drawn in [0, 2^54): with 8 bits of edit index an edit seed fits int64."""
EDIT_INDEX_BITS = 8
TERMS = ("plausibility", "feasibility", "commonsense", "risk", "collision")
"""Names of the reward terms, in :attr:`StepResult.terms`."""
SCORED_OPS = (Op.PERTURB, Op.ADD, Op.RECONFIGURE)
"""Edits whose edited / added agent the plausibility model scores."""


def edit_seed(episode_seed: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
    """Seed of edit ``k`` of an episode: f(s, k) = s * 2^8 + k. [B] int64 -> [B] int64."""
    return (episode_seed << EDIT_INDEX_BITS) | k


@dataclasses.dataclass(frozen=True)
class StepResult:
    """Outcome of one :meth:`EditorCore.step`. Shapes [B] unless said; K = finished rows."""

    reward: torch.Tensor
    """Sum of :attr:`terms` (float32)."""
    terms: dict[str, torch.Tensor]
    """Each reward term of :data:`TERMS` (module docstring), float32 [B]."""
    done: torch.Tensor
    """The episode ended this step (terminated or time_out); the row was reset afterwards."""
    terminated: torch.Tensor
    """The editor played Terminate."""
    time_out: torch.Tensor
    """L_max edits reached without Terminate."""
    accepted: torch.Tensor
    """The edit passed its checks (Terminate is always accepted)."""
    reason: torch.Tensor
    """:class:`~marl_edit.edits.base.Reason` codes (long)."""
    agent: torch.Tensor
    """Agent slot edited or filled, -1 where none (long)."""
    seed: torch.Tensor
    """The edit's seed (:func:`edit_seed`, int64)."""
    base_index: torch.Tensor
    """Pool index of the episode's base scenario (of the episode stepped, before any reset)."""
    n_safe_base: torch.Tensor
    """Safe anchors of that base scenario (long)."""
    n_safe: torch.Tensor
    """Safe anchors of the final scenario on finished rows (use_risk), -1 elsewhere (long)."""
    collided: torch.Tensor
    """The planner collided in the final rollout (finished rows with use_collision whose drive
    is valid, else False)."""
    collided_at_fault: torch.Tensor
    """... and was at fault."""
    invalid: torch.Tensor
    """The final rollout was invalid (``Rollout.invalid``: the planner failed on it; finished
    rows with use_collision, else False). Not a collision: its collision term is 0."""
    finished: torch.Tensor
    """Indices of the rows that finished (long [K], ascending)."""
    final_scenario: Scenario | None
    """The finished rows' final scenarios ([K]), None if K = 0."""
    final_rollout: Rollout | None
    """The planner's closed-loop drive of each final scenario ([K]; None if K = 0 or
    ``use_collision`` is off)."""
    finished_logs: dict[int, EditLog]
    """Row -> edit log of its finished episode (empty unless ``keep_logs``)."""


def scene_observation(
    scenario: Scenario, enabled, edit_count: torch.Tensor
) -> dict[str, torch.Tensor]:
    """The editor's view of ``scenario`` with ``edit_count`` [B] edits made (the keys and
    shapes of :meth:`EditorCore.observation`); ``enabled`` the operations the editor may use."""
    sc = scenario
    meta, agents = action_mask(sc, enabled)
    count = edit_count.clone()
    return {
        "agent_xy": sc.agent_xy,
        "agent_yaw": sc.agent_yaw,
        "agent_speed": sc.agent_speed,
        "agent_valid": sc.agent_valid,
        "agent_size": sc.agent_size,
        "agent_type": sc.agent_type,
        "lane_xy": sc.lane_xy,
        "lane_valid": sc.lane_valid,
        "lane_width": sc.lane_width,
        "region_box": sc.region_box,
        "region_valid": sc.region_valid,
        "meta_mask": meta,
        "agent_mask": agents,
        "edit_count": count,
        "t_now": torch.full_like(count, sc.t_now),
    }


class EditorCore:
    """B editing episodes over the pool of ``cfg`` (module docstring).

    ``planner`` drives the final closed-loop rollout (:class:`~marl_edit.sim.planner.Planner`);
    None for a core that never drives (``RewardConfig.use_collision`` off: a view that drives the
    final scenes itself, as the AEC env does). ``pool`` may be passed to share one loaded pool
    between cores.
    """

    def __init__(
        self,
        cfg: EnvConfig,
        planner: Planner | None = None,
        *,
        pool: Pool | None = None,
        risk_config: RiskConfig = RiskConfig(),
    ):
        if not isinstance(cfg, EnvConfig):
            raise InputError(f"EditorCore: cfg must be an EnvConfig, got {type(cfg).__name__}")
        if planner is None and cfg.reward.use_collision:
            raise InputError(
                "EditorCore: a planner is needed to drive the final scenes "
                "(RewardConfig.use_collision); give one, or switch use_collision off"
            )
        self.cfg = cfg
        self.planner = planner
        self.device = torch.device(cfg.device)
        self.risk_config = risk_config
        self.risk = AnchorRisk(risk_config)
        self.pool = pool if pool is not None else load_pool(cfg, self.risk)
        # float64: a row's sample and score then do not depend on the batch it is evaluated in
        # (float32 matrix products round differently with B; edits.log, "batch invariance")
        self.model = load_default(cfg.reward.model).to(self.device, torch.float64)
        self.traffic = cfg.traffic_mode
        self.generator = torch.Generator().manual_seed(cfg.seed)
        self.novelty = (
            NoveltyArchive(cfg.reward.novelty_decay, floor=cfg.reward.novelty_floor)
            if cfg.reward.novelty_decay < 1
            else None
        )
        """The failure clusters found so far (``RewardConfig.novelty_decay`` < 1), else None."""
        self.reset()

    # ------------------------------------------------------------------------------ state
    @property
    def num_envs(self) -> int:
        return self.cfg.num_envs

    def _draw(self, k: int) -> tuple[torch.Tensor, torch.Tensor]:
        """(pool indices [k], episode seeds [k]) from the generator, on the device."""
        index = self.pool.draw(self.generator, k)
        seeds = torch.randint(
            0, 1 << EPISODE_SEED_BITS, (k,), generator=self.generator, dtype=torch.int64
        )
        return index.to(self.device), seeds.to(self.device)

    def _given(self, index, seeds) -> tuple[torch.Tensor, torch.Tensor]:
        """Checked (pool indices [B], episode seeds [B]) given to :meth:`reset`."""
        B = self.num_envs
        out = []
        bounds = (
            ("base_index", index, self.pool.size),
            ("episode_seed", seeds, 1 << EPISODE_SEED_BITS),
        )
        for name, x, hi in bounds:
            t = torch.as_tensor(x)
            if t.shape != (B,) or t.is_floating_point() or t.dtype == torch.bool:
                raise InputError(
                    f"EditorCore.reset: {name} must be {B} integers, got {tuple(t.shape)} {t.dtype}"
                )
            if bool(((t < 0) | (t >= hi)).any()):
                raise InputError(
                    f"EditorCore.reset: {name} must lie in [0, {hi}), got {t.tolist()}"
                )
            out.append(t.to(device=self.device, dtype=torch.long))
        return out[0], out[1]

    def _base_id(self, index: int) -> str:
        ids = self.pool.scenarios.scenario_id
        return ids[index] if ids else f"{self.pool.spec}#{index}"

    def reset(
        self,
        seed: int | None = None,
        *,
        base_index: torch.Tensor | None = None,
        episode_seed: torch.Tensor | None = None,
    ) -> dict[str, torch.Tensor]:
        """Start B new episodes (re-seeding the generator if ``seed`` is given); returns
        :meth:`observation`.

        ``base_index`` and ``episode_seed`` (both [B] integers, or both None) start given
        episodes instead of drawing them: pool indices and episode seeds as a
        :class:`StepResult` reports them (``base_index``, ``seed >> 8``), so any episode of any
        batch can be run again alone (the generator still moves on as if it had drawn them).
        """
        if seed is not None:
            self.generator.manual_seed(seed)
        B = self.num_envs
        self.base_index, self.episode_seed = self._draw(B)
        if (base_index is None) != (episode_seed is None):
            raise InputError("EditorCore.reset: give both base_index and episode_seed, or neither")
        if base_index is not None:
            self.base_index, self.episode_seed = self._given(base_index, episode_seed)
        self.scenario, self.geometry = self.pool.rows(self.base_index)
        self.edit_count = torch.zeros(B, dtype=torch.long, device=self.device)
        self.n_safe_base = self.pool.n_safe[self.base_index]
        self.n_safe_now = self.n_safe_base.clone()  # safe anchors now (kept by keep_solvable)
        self.logs: list[EditLog] | None = None
        if self.cfg.keep_logs:
            self.logs = [self._new_log(int(i)) for i in self.base_index.tolist()]
        return self.observation()

    def _new_log(self, index: int) -> EditLog:
        return EditLog(self._base_id(index))

    def observation(self) -> dict[str, torch.Tensor]:
        """The editor's view of the current scenarios (the whole logged window, with masks).

        Shapes (B envs, N agent slots, T steps, L lanes, P points, R region slots):
        ``agent_xy`` [B, N, T, 2] [m], ``agent_yaw`` [B, N, T] [rad], ``agent_speed``
        [B, N, T] [m/s], ``agent_valid`` [B, N, T], ``agent_size`` [B, N, 2] (length, width)
        [m], ``agent_type`` [B, N] (AgentType), ``lane_xy`` [B, L, P, 2] [m], ``lane_valid``
        [B, L, P], ``lane_width`` [B, L] [m], ``region_box`` [B, R, 5] (x, y, yaw, length,
        width), ``region_valid`` [B, R], ``meta_mask`` [B, 5] and ``agent_mask`` [B, N]
        (:func:`~marl_edit.edits.action.action_mask`), ``edit_count`` [B] (edits made so far,
        long) and ``t_now`` [B] (the "now" step index, long).
        """
        return scene_observation(self.scenario, self.cfg.edits.enabled, self.edit_count)

    # ------------------------------------------------------------------------------ rewards
    def _plausibility(self, sc: Scenario, agent: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
        """R_plaus of ``agent`` [B] on rows ``rows`` [B] (0 elsewhere), one batched call."""
        out = torch.zeros(sc.batch_size, dtype=torch.float32, device=self.device)
        idx = rows.nonzero()[:, 0]
        if idx.numel():
            with torch.inference_mode():
                r = self.model.reward(sc.index(idx), agent[idx])
            out[idx] = r.to(out.dtype)
        return out

    def _commonsense(self, sc: Scenario, agent: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
        """1 where an added agent breaks a common-sense rule (rows ``rows``), else 0."""
        out = torch.zeros(sc.batch_size, dtype=torch.float32, device=self.device)
        idx = rows.nonzero()[:, 0]
        if idx.numel():
            check = add_agent.commonsense(
                sc.index(idx), agent[idx], geometry=self.geometry.rows(idx)
            )
            out[idx] = (~check.ok).to(out.dtype)
        return out

    # ------------------------------------------------------------------------------ step
    def step(self, action: HybridAction) -> StepResult:
        """Apply one edit per env, score it, end and reset the finished episodes."""
        B, dev, cfg, rc = self.num_envs, self.device, self.cfg, self.cfg.reward
        if action.meta.shape != (B,) or action.agent.shape != (B,) or action.params.dim() != 2:
            raise InputError(
                f"EditorCore.step: action must be meta [B], agent [B], params [B, P] with "
                f"B = {B}, got {tuple(action.meta.shape)}, {tuple(action.agent.shape)}, "
                f"{tuple(action.params.shape)}"
            )
        action = HybridAction(action.meta.to(dev), action.agent.to(dev), action.params.to(dev))
        seed = edit_seed(self.episode_seed, self.edit_count)
        res = apply_edit(
            self.scenario, action, cfg.edits, seed=seed, geometry=self.geometry, model=self.model
        )
        meta = action.meta
        terminated = meta == int(Op.TERMINATE)
        res = self._keep_solvable(res, terminated)
        sc = res.scenario
        zero = torch.zeros(B, dtype=torch.float32, device=dev)
        terms = {name: zero for name in TERMS}

        feas = torch.where(res.accepted, rc.r_ok, -rc.r_bad).to(torch.float32)
        terms["feasibility"] = torch.where(terminated, zero, feas)
        scored = torch.zeros_like(terminated)
        for op in SCORED_OPS:
            scored = scored | (meta == int(op))
        scored = scored & res.accepted
        if rc.use_plausibility:
            terms["plausibility"] = rc.w_plaus * self._plausibility(sc, res.agent, scored)
        added = res.accepted & (meta == int(Op.ADD))
        terms["commonsense"] = -rc.w_commonsense * self._commonsense(sc, res.agent, added)

        self.edit_count = self.edit_count + 1
        time_out = ~terminated & (self.edit_count >= cfg.max_edits)
        done = terminated | time_out
        finished = done.nonzero()[:, 0]
        n_safe = torch.full((B,), -1, dtype=torch.long, device=dev)
        collided = torch.zeros(B, dtype=torch.bool, device=dev)
        at_fault = torch.zeros_like(collided)
        invalid = torch.zeros_like(collided)
        final = drive = None
        if finished.numel():
            final = sc.index(finished)
            if rc.use_risk:
                base = self.base_index[finished]
                road = self.pool.anchor_off_road[base]
                result = self.risk(final, self.pool.anchors.index(base), road_step=road)
                n_safe[finished] = result.n_safe
                terms["risk"] = zero.index_put(
                    (finished,), rc.w_risk * risk_reward(result, self.risk_config).float()
                )
            if rc.use_collision:
                out = drive = rollout(final, self.planner, traffic=self.traffic)
                valid = ~out.invalid  # an invalid drive is not a collision
                invalid[finished] = out.invalid
                collided[finished] = out.collided & valid
                at_fault[finished] = out.collided_at_fault & valid
                counted = at_fault & (n_safe != 0) if rc.col_if_solvable else at_fault
                credit = torch.ones(B, dtype=torch.float32, device=dev)
                if self.novelty is not None:  # a kind found before earns less (env.novelty)
                    found = novelty_keys(final, out)
                    rewarded = counted[finished].tolist()
                    found = [k if r else None for k, r in zip(found, rewarded, strict=True)]
                    factor = torch.tensor(self.novelty.credit(found), dtype=torch.float32)
                    credit = credit.index_copy(0, finished, factor.to(dev))
                terms["collision"] = rc.w_col * counted.float() * credit
        reward = sum(terms.values())

        step = StepResult(
            reward=reward,
            terms=terms,
            done=done,
            terminated=terminated,
            time_out=time_out,
            accepted=res.accepted,
            reason=res.reason,
            agent=res.agent,
            seed=seed,
            base_index=self.base_index,
            n_safe_base=self.n_safe_base,
            n_safe=n_safe,
            collided=collided,
            collided_at_fault=at_fault,
            invalid=invalid,
            finished=finished,
            final_scenario=final,
            final_rollout=drive,
            finished_logs=self._log(action, seed, res, terms, finished),
        )
        self.scenario = sc
        if finished.numel():
            self._reset_rows(finished)
        return step

    def _keep_solvable(self, res: EditResult, terminated: torch.Tensor) -> EditResult:
        """``res`` with the edits refused that leave no safe anchor where there was one
        (``EnvConfig.keep_solvable``): those rows keep their scenario, reason NO_SAFE_ANCHOR.
        Updates :attr:`n_safe_now` of the checked rows."""
        if not self.cfg.keep_solvable:
            return res
        rows = (res.accepted & ~terminated & (self.n_safe_now > 0)).nonzero()[:, 0]
        if not rows.numel():
            return res
        base = self.base_index[rows]
        anchors, road = self.pool.anchors.index(base), self.pool.anchor_off_road[base]
        n = self.risk(res.scenario.index(rows), anchors, road_step=road).n_safe
        bad = rows[n == 0]
        keep = n > 0
        self.n_safe_now = self.n_safe_now.index_copy(0, rows[keep], n[keep])
        if not bad.numel():
            return res
        reason = res.reason.index_fill(0, bad, int(Reason.NO_SAFE_ANCHOR))
        return EditResult(
            scatter_rows(res.scenario, bad, self.scenario.index(bad)),
            reason == Reason.OK,
            reason,
            res.agent.index_fill(0, bad, -1),
        )

    def _log(self, action, seed, res, terms, finished) -> dict[int, EditLog]:
        """Append this step's records to the logs; pop the finished episodes' logs."""
        if self.logs is None:
            return {}
        for b, rec in enumerate(records_of(action, seed, res, rewards=terms)):
            self.logs[b] = self.logs[b].append(rec)
        return {int(b): self.logs[b] for b in finished.tolist()}

    def _reset_rows(self, rows: torch.Tensor) -> None:
        """Replace rows ``rows`` [K] by new draws from the pool (the others untouched)."""
        index, seeds = self._draw(rows.numel())
        base, _ = self.pool.rows(index)
        self.scenario = scatter_rows(self.scenario, rows, base)
        self.base_index = self.base_index.index_copy(0, rows, index)
        self.episode_seed = self.episode_seed.index_copy(0, rows, seeds)
        self.edit_count = self.edit_count.index_fill(0, rows, 0)
        self.n_safe_base = self.pool.n_safe[self.base_index]
        self.n_safe_now = self.n_safe_now.index_copy(0, rows, self.pool.n_safe[index])
        self.geometry = self.pool.geometry.rows(self.base_index)
        if self.logs is not None:
            for b, i in zip(rows.tolist(), index.tolist(), strict=True):
                self.logs[b] = self._new_log(i)
