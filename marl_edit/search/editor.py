"""The editor as a search method: a trained (or uniform-random) editor samples ``budget`` editing
episodes per base, one planner rollout each, and keeps per base the worst for the planner
(:func:`~marl_edit.search.common.worst_of_budget`: an at-fault collision first, else the
smallest gap), beside BO, AdvSim and STRIVE under the same :class:`SearchResult` contract."""

from __future__ import annotations

import dataclasses

import torch

from marl_edit.edits.action import NUM_PARAMS
from marl_edit.scenario import Scenario
from marl_edit.search.common import SearchResult, best_so_far, closest_gap, worst_of_budget
from marl_edit.search.editors import actor_editor, random_editor
from marl_edit.search.episodes import run_chunk
from marl_edit.sim.rollout import Rollout

ROWS_PER_CHUNK = 256
"""Editing episodes run at once (one env row each)."""


def editor_search(env_cfg, pool, planner, actor, *, budget: int, seed: int) -> SearchResult:
    """The editor as a search method: ``budget`` sampled editing episodes per base of ``pool``
    (all of them: episode r of base b is row b * budget + r), one planner rollout each; per base
    the worst episode for the planner (an at-fault collision first, the earliest; else the
    smallest gap). ``actor`` None: uniform-random edits. Returns a
    :class:`~marl_edit.search.common.SearchResult`. Episodes run in env chunks of at most
    :data:`ROWS_PER_CHUNK` rows (:func:`~marl_edit.search.episodes.run_chunk`)."""
    from marl_edit.env import EditorVecEnv
    from marl_edit.env.core import EPISODE_SEED_BITS

    B, R = pool.size, budget
    n = B * R
    g = torch.Generator().manual_seed(seed)
    episode_seeds = torch.randint(0, 1 << EPISODE_SEED_BITS, (n,), generator=g)
    base_of = torch.arange(B).repeat_interleave(R)
    editor = random_editor(NUM_PARAMS) if actor is None else actor_editor(actor)
    finals, drives, logs = [None] * n, [None] * n, [None] * n
    gap = torch.full((n,), float("inf"), dtype=torch.float64)
    fault = torch.zeros(n, dtype=torch.bool)
    for lo in range(0, n, ROWS_PER_CHUNK):
        rows = torch.arange(lo, min(lo + ROWS_PER_CHUNK, n))
        cfg = dataclasses.replace(env_cfg, num_envs=rows.numel(), seed=seed, keep_logs=True)
        env = EditorVecEnv(cfg, planner, pool=pool)
        env.core.reset(base_index=base_of[rows], episode_seed=episode_seeds[rows])
        gaps, last = None, None
        for ep in run_chunk(env, editor, g):
            res, k = ep.result, ep.k
            if res is not last:  # the gaps of every episode a step finished, at once
                gaps, last = closest_gap(res.final_rollout, res.final_scenario), res
            i = int(rows[ep.row])
            finals[i] = res.final_scenario.index([k])
            drives[i] = (res.final_rollout, k)
            logs[i] = ep.log
            gap[i] = gaps[k]
            fault[i] = bool(res.collided_at_fault[ep.row])
    fault2, gap2 = fault.view(B, R), gap.view(B, R)
    pick = worst_of_budget(fault2, gap2)  # the first at-fault collision, else the smallest gap
    chosen = (torch.arange(B) * R + pick).tolist()

    return SearchResult(
        final=Scenario.stack([finals[i] for i in chosen]),
        logs=[logs[i] for i in chosen],
        drive=_gather_rollouts([drives[i] for i in chosen]),
        rollouts=torch.full((B,), R, dtype=torch.long),
        objective=gap2[torch.arange(B), pick],
        best_so_far=best_so_far(fault2),
    )


def _gather_rollouts(parts) -> Rollout:
    """One Rollout of rows ``(rollout, k)`` taken from several rollouts of the same horizon."""
    fields = {}
    for f in dataclasses.fields(Rollout):
        fields[f.name] = torch.stack([getattr(r, f.name)[k] for r, k in parts])
    return Rollout(**fields)
