"""Recordings of the editing environments' episodes: one :class:`~marl_edit.record.episode.
EpisodeWriter` per env, set up from its core (metadata, edit config, plausibility model, the
pool's anchors), and the default folder ``recordings/<job>/<timestamp>/``."""

from __future__ import annotations

import time
from pathlib import Path

import torch

from marl_edit.errors import InputError
from marl_edit.record.episode import EpisodeWriter, config_hash
from marl_edit.record.policy import RecordingPolicy, RecordMode, default_folder


def timestamp() -> str:
    """The local time as ``YYYYmmdd-HHMMSS`` (a folder name of :func:`default_folder`)."""
    return time.strftime("%Y%m%d-%H%M%S")


def episode_writer(
    core,
    policy: RecordingPolicy,
    folder: str | Path | None,
    *,
    job: str,
    planner: str | None = None,
) -> EpisodeWriter | None:
    """The writer of ``core``'s episodes (an :class:`~marl_edit.env.core.EditorCore`), or None
    when ``policy`` is OFF. ``folder`` None: ``recordings/<job>/<timestamp>/``. The core must
    keep edit logs (``EnvConfig.keep_logs``): a recording is replayed from its log."""
    if not isinstance(policy, RecordingPolicy):
        raise InputError(f"{job}: the recording policy must be a RecordingPolicy, got {policy!r}")
    if policy.mode is RecordMode.OFF:
        return None
    if not core.cfg.keep_logs:
        raise InputError(
            f"{job}: recording needs EnvConfig.keep_logs = true (episodes replay from their logs)"
        )
    out = Path(folder) if folder is not None else default_folder(job, timestamp())
    anchors = core.pool.anchors

    def risk(scenarios, base_index: int):
        index = torch.full((scenarios.batch_size,), base_index, device=core.device)
        return core.risk(scenarios, anchors.index(index))

    meta = {
        "source": str(core.pool.spec),
        "config_hash": config_hash(core.cfg),
        "planner": planner or type(core.planner).__name__,
        "job": job,
        "traffic": core.traffic.value,
    }
    return EpisodeWriter(
        policy, out, meta=meta, edit_config=core.cfg.edits, model=core.model, risk=risk
    )


class DriveTraces:
    """The drives of a batched engine, kept per step so that a finished row's drive can be
    recorded (:class:`~marl_edit.env.planner_vec_env.PlannerVecEnv`): each step appends the
    [B, ...] tensors once; a row's drive is its start state plus its steps since then. Only
    the steps of running drives are kept (at most the horizon)."""

    def __init__(self, state):
        self.steps: list[dict[str, torch.Tensor]] = []
        self.offset = 0
        """Absolute index of ``steps[0]``."""
        B = state.agent_state.shape[0]
        self.begin = [0] * B
        """Absolute step index at which each row's drive began."""
        self.start = [state.agent_state[b].clone() for b in range(B)]
        self.start_valid = [state.agent_valid[b].clone() for b in range(B)]

    def append(self, state, info) -> None:
        """After ``engine.step`` (before any reset): this step's states and flags."""
        self.steps.append(
            {
                "state": state.agent_state,
                "valid": state.agent_valid,
                "action": info.action,
                "collision": info.collision,
                "offroad": info.offroad,
                "off_map": info.off_map,
            }
        )

    def rollout(self, b: int, state, contact: torch.Tensor, at_fault: torch.Tensor):
        """Row ``b``'s drive up to the last step as a B = 1 Rollout (``state``: the engine
        state after that step, before a reset; ``contact`` / ``at_fault`` of its contacts)."""
        from marl_edit.sim.rollout import Rollout

        rows = self.steps[self.begin[b] - self.offset :]

        def seq(key):
            return torch.stack([r[key][b] for r in rows], 0)[None]

        states = torch.cat([self.start[b][:, None], seq("state")[0].transpose(0, 1)], 1)[None]
        valid = torch.cat([self.start_valid[b][:, None], seq("valid")[0].transpose(0, 1)], 1)
        return Rollout(
            ego=states[:, 0],
            ego_action=seq("action"),
            agent_state=states,
            agent_valid=valid[None],
            collision=seq("collision"),
            offroad=seq("offroad"),
            off_map=seq("off_map"),
            first_collision=state.first_collision[b : b + 1],
            collided_with=state.collided_with[b : b + 1],
            contact=contact[b : b + 1],
            at_fault=at_fault[b : b + 1],
        )

    def restarted(self, rows: list[int], state) -> None:
        """Rows ``rows`` started new drives (``state`` after the reset): their drives begin at
        the next step; steps no running drive needs are dropped."""
        now = self.offset + len(self.steps)
        for b in rows:
            self.begin[b] = now
            self.start[b] = state.agent_state[b].clone()
            self.start_valid[b] = state.agent_valid[b].clone()
        first = min(self.begin)
        if first > self.offset:
            del self.steps[: first - self.offset]
            self.offset = first
