"""``ppo``: an RL driver trained with rsl-rl PPO in :class:`~marl_edit.env.PlannerVecEnv`.

The policy is rsl-rl's own ``MLPModel`` (empirical observation normalisation, an MLP, the
:class:`~marl_edit.models.categorical_distribution.CategoricalDistribution` over highway-env's
five meta-actions) reading the AV's highway-env ``Kinematics`` table
(:attr:`~marl_edit.sim.planner.Observation.kinematics`, flattened: ``vehicles_count`` x
``features``). It decides once every ``decision_period`` 0.1 s steps (default 10: highway-env's
``policy_frequency`` of 1 Hz): the greedy meta-action at the first step of a period, IDLE at the
others, which is what highway-env does with one meta-action per policy step (its controllers
hold the target lane and speed in between). ``marl-edit pretrain planner-ppo`` trains it
(:mod:`marl_edit.jobs.pretrain_planner_ppo`).

Weights file (``torch.load(weights_only=True)``)::

    {"format": "marl_edit.planner_ppo", "version": 1,
     "obs_dim": int, "hidden_dims": [int, ...], "activation": str,
     "decision_period": int, "observation": {KinematicsConfig fields},
     "state_dict": {the actor MLPModel's tensors}, "meta": {...}}
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import torch

from marl_edit.errors import MarlEditError
from marl_edit.files import (
    FileFormatError,
    atomic_torch_save,
    check_finite_tensors,
    check_header,
    check_state_dict,
    load_torch,
)
from marl_edit.geometry.lanes import LaneGeometry
from marl_edit.scenario import Scenario
from marl_edit.sim.controllers import MetaAction
from marl_edit.sim.observation import KinematicsConfig
from marl_edit.sim.planner import ActionKind, Observation

FORMAT = "marl_edit.planner_ppo"
VERSION = 1
NUM_META = len(MetaAction)
"""highway-env's DiscreteMetaAction size (LANE_LEFT, IDLE, LANE_RIGHT, FASTER, SLOWER)."""
POLICY_GROUP = "policy"
SHIPPED = Path(__file__).resolve().parents[1] / "assets" / "planner_ppo.pt"
"""The default weights the package ships (``marl-edit pretrain planner-ppo --install``)."""


class PlannerWeightsError(MarlEditError):
    """A planner weights file cannot be used; the message names the file and field."""


def build_actor(obs_dim: int, hidden_dims, activation: str = "elu") -> torch.nn.Module:
    """rsl-rl's ``MLPModel`` as the PPO job trains it: obs [B, obs_dim] -> 5 logits."""
    from rsl_rl.models import MLPModel
    from tensordict import TensorDict

    from marl_edit.models.categorical_distribution import CategoricalDistribution

    obs = TensorDict({POLICY_GROUP: torch.zeros(1, obs_dim)}, batch_size=[1])
    return MLPModel(
        obs,
        {"actor": [POLICY_GROUP]},
        "actor",
        1,
        hidden_dims=list(hidden_dims),
        activation=activation,
        obs_normalization=True,
        distribution_cfg={"class_name": CategoricalDistribution, "num_actions": NUM_META},
    )


def save_weights(
    path: str | os.PathLike,
    actor: torch.nn.Module,
    *,
    hidden_dims,
    activation: str,
    decision_period: int,
    observation: KinematicsConfig = KinematicsConfig(),
    meta: dict | None = None,
) -> Path:
    """Write the actor's weights (module docstring) atomically."""
    state = {k: v.detach().cpu().clone() for k, v in actor.state_dict().items()}
    return atomic_torch_save(
        {
            "format": FORMAT,
            "version": VERSION,
            "obs_dim": int(actor.obs_dim),
            "hidden_dims": [int(h) for h in hidden_dims],
            "activation": str(activation),
            "decision_period": int(decision_period),
            "observation": {
                k: list(v) if isinstance(v, tuple) else v
                for k, v in dataclasses.asdict(observation).items()
            },
            "state_dict": state,
            "meta": dict(meta or {}),
        },
        path,
    )


def _field(data: dict, key: str, kind, path: Path):
    v = data.get(key)
    if not isinstance(v, kind) or isinstance(v, bool):
        raise PlannerWeightsError(f"{path}: field {key!r} is {v!r}, expected {kind.__name__}")
    return v


def _tuples(v):
    """Lists (as a file stores the config's tuples) back to tuples, nested."""
    return tuple(_tuples(x) for x in v) if isinstance(v, list | tuple) else v


def load_weights(path: str | os.PathLike) -> dict:
    """The checked content of a weights file (module docstring); errors name file and field."""
    path = Path(path)
    try:
        data = load_torch(path, "PPO planner weights")
        check_header(data, FORMAT, VERSION, path)
    except FileFormatError as e:
        raise PlannerWeightsError(str(e)) from None
    obs_dim = _field(data, "obs_dim", int, path)
    hidden = _field(data, "hidden_dims", list, path)
    if not hidden or not all(isinstance(h, int) and h > 0 for h in hidden):
        raise PlannerWeightsError(f"{path}: field 'hidden_dims' is {hidden!r}")
    period = _field(data, "decision_period", int, path)
    if period < 1:
        raise PlannerWeightsError(f"{path}: field 'decision_period' is {period}, expected >= 1")
    _field(data, "activation", str, path)
    _field(data, "state_dict", dict, path)
    obs = _field(data, "observation", dict, path)
    try:
        kin = KinematicsConfig(**{k: _tuples(v) for k, v in obs.items()})
    except (TypeError, ValueError) as e:
        raise PlannerWeightsError(f"{path}: field 'observation': {e}") from None
    if obs_dim != kin.vehicles_count * len(kin.features):
        raise PlannerWeightsError(
            f"{path}: field 'obs_dim' is {obs_dim}, but the observation has "
            f"{kin.vehicles_count} x {len(kin.features)} entries"
        )
    check_finite_tensors(data["state_dict"], path, "state_dict", PlannerWeightsError)
    dims = [obs_dim, *hidden, NUM_META]  # the MLP's weights: sum of (a + 1) b per layer
    need = sum((a + 1) * b for a, b in zip(dims, dims[1:], strict=False))
    have = sum(v.numel() for v in data["state_dict"].values())
    if need > have:  # checked before the actor is built: a huge width would allocate it
        raise PlannerWeightsError(
            f"{path}: fields 'obs_dim' and 'hidden_dims' make an actor of {need} weights, its "
            f"'state_dict' holds {have}"
        )
    try:  # torch's generator as it was (building initialises weights): no number changes
        with torch.random.fork_rng(devices=[]):
            expected = build_actor(obs_dim, hidden, data["activation"]).state_dict()
    except (ValueError, TypeError, KeyError, RuntimeError) as e:
        why = " ".join(str(e).split())
        raise PlannerWeightsError(f"{path}: its fields do not build an actor ({why})") from None
    check_state_dict(data["state_dict"], expected, path, "state_dict", PlannerWeightsError)
    return {**data, "observation": kin}


class PPOPlanner:
    """A trained PPO meta-action policy as a batched planner (module docstring).

    ``greedy`` (default True): the most likely meta-action; False samples it from the policy's
    categorical distribution with ``generator`` (seeded: ``seed``).
    """

    action_kind = ActionKind.META

    def __init__(
        self,
        actor: torch.nn.Module,
        decision_period: int = 10,
        observation: KinematicsConfig = KinematicsConfig(),
        *,
        greedy: bool = True,
        seed: int = 0,
        device: str | torch.device = "cpu",
    ):
        self.device = torch.device(device)
        self.actor = actor.to(self.device).eval()
        self.decision_period = int(decision_period)
        self.observation = observation
        self.greedy = greedy
        self.generator = torch.Generator(self.device).manual_seed(seed)
        self.obs_dim = int(actor.obs_dim)

    @classmethod
    def from_file(cls, path: str | os.PathLike, device: str | torch.device = "cpu", **kw):
        """A planner from a weights file written by :func:`save_weights`."""
        data = load_weights(path)
        actor = build_actor(data["obs_dim"], data["hidden_dims"], data["activation"])
        try:
            actor.load_state_dict(data["state_dict"], strict=True)
        except RuntimeError as e:
            first = str(e).splitlines()[0]
            raise PlannerWeightsError(f"{path}: field 'state_dict' does not fit: {first}") from None
        return cls(actor, data["decision_period"], data["observation"], device=device, **kw)

    def reset(
        self, scenario: Scenario, geometry: LaneGeometry, mask: torch.Tensor | None = None
    ) -> None:
        """Stateless between steps (the decision schedule follows ``obs.step``)."""

    @torch.no_grad()
    def logits(self, kinematics: torch.Tensor) -> torch.Tensor:
        """Meta-action logits of Kinematics tables [B, V, F]. Shape: [B, 5]."""
        from tensordict import TensorDict

        flat = kinematics.to(self.device, torch.float32).reshape(kinematics.shape[0], -1)
        if flat.shape[1] != self.obs_dim:
            raise ValueError(
                f"PPOPlanner: the Kinematics observation has {flat.shape[1]} entries, the policy "
                f"reads {self.obs_dim} (observation config {self.observation})"
            )
        td = TensorDict({POLICY_GROUP: flat}, batch_size=[flat.shape[0]])
        return self.actor.mlp(self.actor.get_latent(td))

    def act(self, obs: Observation) -> torch.Tensor:
        """Meta-action indices [B] (long): the policy's at the first step of each period, IDLE
        at the others."""
        B = obs.ego.shape[0]
        idle = torch.full((B,), int(MetaAction.IDLE), dtype=torch.long, device=obs.ego.device)
        mask, any_due = obs.steps_where(self.decision_period)
        if not any_due:
            return idle
        logits = self.logits(obs.kinematics)
        if self.greedy:
            choice = logits.argmax(-1)
        else:
            choice = torch.multinomial(logits.softmax(-1), 1, generator=self.generator)[:, 0]
        choice = choice.to(idle.device)
        return choice if mask is None else torch.where(mask.to(idle.device), choice, idle)


def default(device: str | torch.device = "cpu") -> PPOPlanner:
    """The shipped PPO planner (:data:`SHIPPED`)."""
    if not SHIPPED.is_file():
        raise PlannerWeightsError(
            f"{SHIPPED}: the shipped PPO planner weights are missing; rebuild them with "
            "`marl-edit pretrain planner-ppo --install`"
        )
    return PPOPlanner.from_file(SHIPPED, device)
