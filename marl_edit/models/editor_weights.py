"""Editor checkpoints: what ``marl-edit train`` writes and ``generate`` / ``play --editor``
load, plain data read back with ``torch.load(weights_only=True)``::

    {"format": "marl_edit.editor_checkpoint", "version": 1,
     "iteration": int,                 # PPO iterations done (the next run continues from it + 1)
     "policy": {...},                  # PolicyConfig as plain data: rebuilds the actor / critic
     "env": {...},                     # the EnvConfig trained on (pool, edits, rewards)
     "planner": str,                   # the frozen planner
     "actor": {name: tensor}, "critic": {...}, "optimizer": {...},
     "rng": {"torch": ByteTensor, "env": ByteTensor},  # torch's global and the core's generator
     "stats": {...}}                   # the last iteration's episode statistics

Written atomically (:func:`marl_edit.files.atomic_torch_save`); a reader never sees half a file.
"""

from __future__ import annotations

import copy
import dataclasses
from pathlib import Path

import torch

from marl_edit.config import ConfigError, to_dict
from marl_edit.config.fields import check_int
from marl_edit.errors import MarlEditError
from marl_edit.files import FileFormatError, atomic_torch_save, check_header, load_torch
from marl_edit.models.vectornet import SHIPPED_ENCODER, VectorNetConfig

FORMAT = "marl_edit.editor_checkpoint"
VERSION = 1


class EditorCheckpointError(MarlEditError):
    """An editor checkpoint is unreadable or malformed; names the file and field."""


@dataclasses.dataclass(frozen=True)
class PolicyConfig:
    """The editor's hybrid actor and its critic (:mod:`marl_edit.models.editor_policy`)."""

    encoder: VectorNetConfig = VectorNetConfig()
    """Encoder size and polylines (ignored where ``encoder_path`` is given: that file's config
    is used)."""
    encoder_path: str | None = None
    """A pretrained encoder (``marl-edit pretrain forecast``) that initialises both encoders;
    ``default`` = the one the package ships (``marl_edit/assets/vectornet_forecast.pt``)."""
    hidden_dims: tuple[int, ...] = (128,)
    """MLP widths after the encoder."""
    init_std: float = 0.5
    """Initial std of the continuous parameters (before the tanh squash)."""

    def __post_init__(self):
        if not self.hidden_dims:
            raise ConfigError("policy.hidden_dims must list at least one width, got []")
        for i, h in enumerate(self.hidden_dims):
            check_int(f"policy.hidden_dims[{i}]", h, 1)
        if not (isinstance(self.init_std, float | int) and 0 < float(self.init_std) < 10):
            raise ConfigError(f"policy.init_std must be in (0, 10), got {self.init_std!r}")
        if self.encoder_path is not None and not self.encoder_file().is_file():
            raise ConfigError(f"policy.encoder_path: no such file {self.encoder_file()}")

    def encoder_file(self) -> Path | None:
        """The pretrained encoder file (``default``: the shipped one), None if not used."""
        if self.encoder_path is None:
            return None
        if self.encoder_path == "default":
            return SHIPPED_ENCODER
        return Path(self.encoder_path).expanduser()

    def model_cfgs(self) -> tuple[dict, dict]:
        """The ``actor`` and ``critic`` entries of an rsl-rl train config."""
        from marl_edit.models import EditorActor, EditorCritic, HybridDistribution

        if self.encoder_path is not None:
            enc = {"encoder_path": str(self.encoder_file())}
        else:
            enc = {"encoder": to_dict(self.encoder)}
        actor = {
            "class_name": EditorActor,
            **copy.deepcopy(enc),
            "hidden_dims": list(self.hidden_dims),
            "distribution_cfg": {"class_name": HybridDistribution, "init_std": self.init_std},
        }
        critic = {"class_name": EditorCritic, **enc, "hidden_dims": list(self.hidden_dims)}
        return actor, critic


def actor_kwargs(runner, policy: PolicyConfig) -> dict:
    """Plain-data constructor arguments of the runner's actor (the encoder's full config as
    built, so a checkpoint rebuilds it without the pretrained file)."""
    return {
        "encoder": to_dict(runner.alg.actor.encoder.cfg),
        "hidden_dims": list(policy.hidden_dims),
        "distribution_cfg": {"init_std": float(policy.init_std)},
    }


def save(
    path: str | Path,
    runner,
    *,
    iteration: int,
    policy: PolicyConfig,
    env: dict,
    planner: str,
    env_generator: torch.Generator,
    stats: dict | None = None,
) -> Path:
    """Write the runner's actor, critic and optimizer with the configs that rebuild them."""
    saved = runner.alg.save()
    return atomic_torch_save(
        {
            "format": FORMAT,
            "version": VERSION,
            "iteration": int(iteration),
            "policy": to_dict(policy),
            "actor_kwargs": actor_kwargs(runner, policy),
            "env": env,
            "planner": str(planner),
            "actor": {k: v.detach().cpu() for k, v in saved["actor_state_dict"].items()},
            "critic": {k: v.detach().cpu() for k, v in saved["critic_state_dict"].items()},
            "optimizer": saved["optimizer_state_dict"],
            "rng": {"torch": torch.get_rng_state(), "env": env_generator.get_state()},
            "stats": dict(stats or {}),
        },
        path,
    )


def slim(src: str | Path, dest: str | Path) -> Path:
    """Copy checkpoint ``src`` to ``dest`` without what only training needs (critic, optimizer,
    random state): the inference file ``generate`` / ``play --editor`` load."""
    ck = load(src)
    ck.update(critic={}, optimizer={}, rng={}, stats=dict(ck.get("stats", {})))
    return atomic_torch_save(ck, dest)


def load(path: str | Path) -> dict:
    """Read and check an editor checkpoint (``torch.load(weights_only=True)``)."""
    path = Path(path).expanduser()
    try:
        ck = load_torch(path, "editor checkpoint")
        check_header(ck, FORMAT, VERSION, path)
    except FileFormatError as e:
        raise EditorCheckpointError(str(e)) from None
    fields = {
        "iteration": int,
        "policy": dict,
        "actor_kwargs": dict,
        "env": dict,
        "planner": str,
        "actor": dict,
        "critic": dict,
        "optimizer": dict,
        "rng": dict,
    }
    for key, tp in fields.items():
        if not isinstance(ck.get(key), tp):
            raise EditorCheckpointError(f"{path}: field '{key}' is missing or not a {tp.__name__}")
    return ck


def load_actor(path: str | Path, obs, device: str = "cpu"):
    """(the trained :class:`~marl_edit.models.EditorActor` of checkpoint ``path`` in eval mode,
    built for the observation TensorDict ``obs`` of an ``EditorVecEnv``; the checkpoint)."""
    from marl_edit.models import EDITOR_OBS_GROUPS, EditorActor, HybridDistribution

    ck = load(path)
    kw = copy.deepcopy(ck["actor_kwargs"])
    kw["distribution_cfg"] = {"class_name": HybridDistribution, **kw.get("distribution_cfg", {})}
    try:
        actor = EditorActor(obs, copy.deepcopy(EDITOR_OBS_GROUPS), "actor", _action_dim(ck), **kw)
        actor.load_state_dict(ck["actor"])
    except (RuntimeError, KeyError, ValueError, TypeError, ConfigError) as e:
        raise EditorCheckpointError(f"{path}: field 'actor' does not fit: {e}") from None
    return actor.to(device).eval(), ck


def _action_dim(ck: dict) -> int:
    """The flat action width the actor was built for (2 + P, from its parameter head)."""
    for k, v in ck["actor"].items():
        if k.endswith("param_head.weight"):
            return 2 + int(v.shape[0])
    raise EditorCheckpointError("editor checkpoint: field 'actor' has no param_head")
