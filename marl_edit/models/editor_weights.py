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

from marl_edit.checkpoint import check_optimizer_state
from marl_edit.config import ConfigError, to_dict
from marl_edit.config.fields import check_int
from marl_edit.errors import MarlEditError
from marl_edit.files import (
    FileFormatError,
    atomic_torch_save,
    check_header,
    check_state_dict,
    load_torch,
)
from marl_edit.models.vectornet import SHIPPED_ENCODER, VectorNetConfig

FORMAT = "marl_edit.editor_checkpoint"
VERSION = 1
ACTOR_KWARGS = ("encoder", "hidden_dims", "activation", "distribution_cfg")
"""The ``actor_kwargs`` keys a checkpoint may give :class:`~marl_edit.models.EditorActor`: what
:func:`actor_kwargs` writes, and the activation (never another file to load, nor a class)."""
MAX_ITERATION = 10**9
"""The largest ``iteration`` a checkpoint may record (a billion PPO iterations: years of work)."""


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
    novelty: dict | None = None,
) -> Path:
    """Write the runner's actor, critic and optimizer with the configs that rebuild them (and
    the env's novelty archive, ``NoveltyArchive.state()``, where it keeps one)."""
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
            "novelty": novelty,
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
    """Read and check an editor checkpoint (``torch.load(weights_only=True)``): the header, each
    field's type, no NaN or inf in any tensor; errors name the file and field."""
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
        if not isinstance(ck.get(key), tp) or (tp is int and isinstance(ck[key], bool)):
            raise EditorCheckpointError(f"{path}: field '{key}' is missing or not a {tp.__name__}")
    check_int(
        f"{path}: field 'iteration'", ck["iteration"], 0, EditorCheckpointError, MAX_ITERATION
    )
    for part in ("actor", "critic"):
        for k, v in ck[part].items():
            if not torch.is_tensor(v):
                raise EditorCheckpointError(
                    f"{path}: field '{part}.{k}' is a {type(v).__name__}, expected a tensor"
                )
    for k, v in ck["rng"].items():
        if not torch.is_tensor(v) or v.dtype != torch.uint8:
            raise EditorCheckpointError(f"{path}: field 'rng.{k}' is not a generator state")
    unknown = sorted(str(k) for k in ck["actor_kwargs"] if k not in ACTOR_KWARGS)
    if unknown:
        raise EditorCheckpointError(
            f"{path}: field 'actor_kwargs.{unknown[0]}' is unknown (known: "
            f"{', '.join(ACTOR_KWARGS)})"
        )
    dist = ck["actor_kwargs"].get("distribution_cfg", {})
    if not isinstance(dist, dict) or "class_name" in dist:  # never a class named by the file
        raise EditorCheckpointError(
            f"{path}: field 'actor_kwargs.distribution_cfg' must be a mapping of "
            "HybridDistribution's arguments (no class_name)"
        )
    return ck


def load_actor(path: str | Path, obs, device: str = "cpu"):
    """(the trained :class:`~marl_edit.models.EditorActor` of checkpoint ``path`` in eval mode,
    built for the observation TensorDict ``obs`` of an ``EditorVecEnv``; the checkpoint).

    The actor is built on the ``meta`` device first (no memory: a checkpoint's widths cannot
    allocate a huge model) and the checkpoint's weights checked against it, key by key."""
    ck = load(path)
    path = Path(path).expanduser()
    with torch.device("meta"):
        check_state_dict(
            ck["actor"],
            build_actor(ck, obs, path).state_dict(),
            path,
            "actor",
            EditorCheckpointError,
        )
    actor = build_actor(ck, obs, path)
    actor.load_state_dict(ck["actor"])
    actor.source = str(path)  # named by a non-finite output (search.editors.actor_editor)
    return actor.to(device).eval(), ck


def build_actor(ck: dict, obs, path: Path):
    """An untrained :class:`~marl_edit.models.EditorActor` of checkpoint ``ck``'s
    ``actor_kwargs`` for observation ``obs``; a bad argument raises naming the file."""
    from marl_edit.models import EDITOR_OBS_GROUPS, EditorActor, HybridDistribution

    kw = copy.deepcopy(ck["actor_kwargs"])
    kw["distribution_cfg"] = {**kw.get("distribution_cfg", {}), "class_name": HybridDistribution}
    dim = _action_dim(ck, path)
    try:
        return EditorActor(obs, copy.deepcopy(EDITOR_OBS_GROUPS), "actor", dim, **kw)
    except (RuntimeError, KeyError, ValueError, TypeError, AttributeError) as e:
        why = " ".join(str(e).split())
        raise EditorCheckpointError(
            f"{path}: field 'actor_kwargs' does not build an editor actor ({why})"
        ) from None


def restore(ck: dict, path: str | Path, runner, env_generator: torch.Generator, core=None) -> None:
    """Load checkpoint ``ck`` (of file ``path``, :func:`load`) into an rsl-rl ``runner`` to
    continue its training: actor, critic, optimizer, iteration count, torch's global generator
    and ``env_generator``, and the novelty archive of ``core`` (an ``EditorCore``) where both
    keep one. What does not fit raises naming the file and field."""
    alg = runner.alg
    for part in ("actor", "critic"):
        module = getattr(alg, f"_raw_{part}", getattr(alg, part))  # rsl-rl's, not DDP's wrapper
        check_state_dict(ck[part], module.state_dict(), path, part, EditorCheckpointError)
    try:
        check_optimizer_state(ck["optimizer"], alg.optimizer)
        alg.load(
            {
                "actor_state_dict": ck["actor"],
                "critic_state_dict": ck["critic"],
                "optimizer_state_dict": ck["optimizer"],
            },
            None,
            strict=True,
        )
    except (RuntimeError, KeyError, ValueError, TypeError, IndexError) as e:
        why = " ".join(str(e).split())
        raise EditorCheckpointError(f"{path}: field 'optimizer' does not fit ({why})") from None
    runner.current_learning_iteration = ck["iteration"]
    for key, set_state in (("torch", torch.set_rng_state), ("env", env_generator.set_state)):
        if key not in ck["rng"]:
            raise EditorCheckpointError(f"{path}: field 'rng.{key}' is missing")
        try:
            set_state(ck["rng"][key])
        except (RuntimeError, TypeError, ValueError) as e:
            why = " ".join(str(e).split())
            raise EditorCheckpointError(f"{path}: field 'rng.{key}' does not fit ({why})") from None
    if core is not None and getattr(core, "novelty", None) is not None:
        state = ck.get("novelty")
        if not isinstance(state, dict) or not isinstance(state.get("counts"), dict):
            raise EditorCheckpointError(
                f"{path}: field 'novelty' is missing or not an archive, but the env's "
                "RewardConfig.novelty_decay < 1 keeps one (resume with the same reward config)"
            )
        core.novelty.counts = {str(k): int(v) for k, v in state["counts"].items()}


def _action_dim(ck: dict, path: Path) -> int:
    """The flat action width the actor was built for (2 + P, from its parameter head)."""
    for k, v in ck["actor"].items():
        if str(k).endswith("param_head.weight") and torch.is_tensor(v) and v.dim() == 2:
            return 2 + int(v.shape[0])
    raise EditorCheckpointError(f"{path}: field 'actor' has no param_head.weight of shape [P, H]")
