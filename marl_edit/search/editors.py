"""Editors: what chooses the edits of an editing episode, and the editor checkpoints they load.

An :data:`Editor` is a function ``(observation, generator) -> flat actions [B, 2 + P]`` of the
``EditorVecEnv`` observation (``marl_edit.env.vec_env``); its draws come from the generator
alone, so one seed gives the same edits twice. Three are built here:

- :func:`actor_editor`: a trained :class:`~marl_edit.models.EditorActor` (``marl-edit train``);
- :func:`random_editor`: uniform over each row's valid meta-actions and agent slots, parameters
  uniform in [-1, 1] (the baseline at the same rollout budget);
- :func:`perturb_only_editor`: the paper's M0 operation set (PerturbAgent, then Terminate).

:func:`editor_env` builds the batched editing env a checkpoint was trained in (its
``EnvConfig``, with the pool, batch, seed and device a caller gives) and its actor.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path

import torch

from marl_edit.config import ConfigError
from marl_edit.errors import MarlEditError

Editor = Callable[[object, torch.Generator], torch.Tensor]
"""(observation TensorDict, generator) -> flat actions [B, 2 + P]."""
SHIPPED_EDITOR = Path(__file__).resolve().parents[1] / "assets" / "editor_highway_idm.pt"
"""The editor the package ships (``marl-edit train --install``)."""
DEFAULT = "default"
"""A checkpoint spec naming :data:`SHIPPED_EDITOR`."""


def checkpoint_path(spec: str) -> Path:
    """The file of an editor checkpoint spec: ``default`` (the shipped editor) or a path."""
    return SHIPPED_EDITOR if spec == DEFAULT else Path(spec).expanduser()


def random_editor(
    num_params: int, *, p_terminate: float | None = None, p_invalid: float = 0.0
) -> Editor:
    """Uniform over the valid meta-actions and agent slots of each row's mask, parameters
    uniform in [-1, 1] (the baseline at the same rollout budget).

    ``p_terminate``: Terminate with this probability, else a valid meta-action other than
    Terminate, uniformly (Terminate when there is none); None: Terminate is one of the valid
    meta-actions, drawn like the others. ``p_invalid``: with this probability a row's meta-action
    and slot are drawn without the masks (any operation, any slot: they exercise the edits'
    refusals)."""
    from marl_edit.edits.base import Op

    def act(obs, g: torch.Generator) -> torch.Tensor:
        metas = obs["meta_mask"].float()
        B = metas.shape[0]
        if p_terminate is None:
            meta = torch.multinomial(metas, 1, generator=g)
        else:
            others = metas.clone()
            others[:, int(Op.TERMINATE)] = 0.0
            has = others.sum(-1, keepdim=True) > 0
            pick = torch.multinomial(torch.where(has, others, 1.0), 1, generator=g)
            stop = (torch.rand(B, 1, generator=g) < p_terminate) | ~has
            meta = torch.where(stop, int(Op.TERMINATE), pick)
        agents = obs["agent_mask"].float()
        agents = torch.where(agents.sum(-1, keepdim=True) > 0, agents, 1.0)
        agent = torch.multinomial(agents, 1, generator=g)
        params = torch.rand(B, num_params, generator=g) * 2 - 1
        if p_invalid > 0:
            wild = torch.rand(B, 1, generator=g) < p_invalid
            any_meta = torch.randint(0, metas.shape[1], (B, 1), generator=g)
            any_agent = torch.randint(0, agents.shape[1], (B, 1), generator=g)
            meta = torch.where(wild, any_meta, meta)
            agent = torch.where(wild, any_agent, agent)
        return torch.cat([meta.float(), agent.float(), params], 1)

    return act


def perturb_only_editor(num_params: int, p_terminate: float = 0.2) -> Editor:
    """The M0 operation set: PerturbAgent on a valid slot (Terminate with ``p_terminate``, or
    when no slot is valid), parameters uniform in [-1, 1]."""
    from marl_edit.edits.base import Op

    def act(obs, g: torch.Generator) -> torch.Tensor:
        agents = obs["agent_mask"].float()
        has = agents.sum(-1) > 0
        stop = (torch.rand(agents.shape[0], generator=g) < p_terminate) | ~has
        meta = torch.where(stop, int(Op.TERMINATE), int(Op.PERTURB)).float()[:, None]
        agents = torch.where(has[:, None], agents, 1.0)
        agent = torch.multinomial(agents, 1, generator=g).float()
        params = torch.rand(agents.shape[0], num_params, generator=g) * 2 - 1
        return torch.cat([meta, agent, params], 1)

    return act


def actor_editor(actor, greedy: bool = False) -> Editor:
    """A trained :class:`~marl_edit.models.EditorActor`: samples (seeded by the generator; torch's
    global generator is left as it was) or its mode. A non-finite head output (weights that
    overflow) raises :class:`~marl_edit.errors.InputError` naming the checkpoint."""
    from marl_edit.models import EditorActor

    check = {"check_finite": True} if isinstance(actor, EditorActor) else {}

    def act(obs, g: torch.Generator) -> torch.Tensor:
        state = torch.get_rng_state()
        torch.manual_seed(int(torch.randint(0, 2**62, (1,), generator=g)))
        try:
            with torch.inference_mode():
                return actor(obs, stochastic_output=not greedy, **check).clone()
        finally:
            torch.set_rng_state(state)

    return act


def editor_env(
    checkpoint: str,
    *,
    scenarios: str | None,
    num_envs: int,
    seed: int,
    device: str,
    planner,
    record=None,
    record_dir=None,
    pool_size: int | None = None,
    pool_seed: int | None = None,
    pool=None,
):
    """(EditorVecEnv, actor, checkpoint dict, planner spec) for an editor checkpoint (a spec of
    :func:`checkpoint_path`): the env config it was trained in, with the pool (``scenarios``,
    its size and seed; None = the checkpoint's), batch, seed and device given, edit logs kept.
    ``planner``: a spec string, a planner object (:func:`marl_edit.planners.resolve`) or None
    (the checkpoint's). ``pool``: an already built :class:`~marl_edit.env.pool.Pool` of that config
    (not rebuilt)."""
    from marl_edit.config import build as build_config
    from marl_edit.env import EditorVecEnv, EnvConfig
    from marl_edit.models import editor_weights
    from marl_edit.models.editor_weights import EditorCheckpointError
    from marl_edit.planners import resolve
    from marl_edit.record.policy import RecordingPolicy

    path = checkpoint_path(checkpoint)
    if not path.is_file():
        raise ConfigError(f"checkpoint: no such file {path}")
    ck = editor_weights.load(path)
    try:
        env_cfg = build_config(EnvConfig, ck["env"], "env")
    except ConfigError as e:
        raise ConfigError(f"{path}: {e}") from None
    changes = {"num_envs": num_envs, "seed": seed, "device": device, "keep_logs": True}
    if scenarios is not None:
        changes["pool"] = scenarios
    if pool_size is not None:
        changes["pool_size"] = pool_size
    if pool_seed is not None:
        changes["pool_seed"] = pool_seed
    env_cfg = dataclasses.replace(env_cfg, **changes)
    try:
        frozen, spec = resolve(str(ck["planner"]) if planner is None else planner, device)
    except MarlEditError as e:
        if planner is not None:
            raise
        raise EditorCheckpointError(f"{path}: field 'planner': {e}") from None
    torch.manual_seed(seed)
    env = EditorVecEnv(
        env_cfg, frozen, record=record or RecordingPolicy(), record_dir=record_dir, pool=pool
    )
    actor, ck = editor_weights.load_actor(path, env.get_observations(), device)
    return env, actor, ck, spec
