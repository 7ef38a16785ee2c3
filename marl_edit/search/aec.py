"""Editors as the ``editor`` agent of the PettingZoo AEC env (:func:`marl_edit.env.aec_env`, B
= 1), and one AEC episode played by an editor and a planner policy (``marl-edit play``).

- :class:`RandomEditor`: the uniform-random editor (:func:`~marl_edit.search.editors.random_editor`)
  on the AEC action mask: with probability ``p_invalid`` an unmasked draw (any meta-action, any
  slot: exercises the rejections), otherwise a valid meta-action (Terminate with probability
  ``p_terminate``, else uniform over the other valid ones) and a valid agent slot; parameters
  uniform in [-1, 1];
- :class:`TrainedEditor`: a trained editor's actor on the env core's observation.

Both are seeded by ``seed``: one seed, the same actions.
"""

from __future__ import annotations

import dataclasses

from marl_edit.config.fields import check_in_range

EDITOR_TERMS = ("plausibility", "feasibility", "commonsense", "risk", "collision")
"""The editor's reward terms (the AEC env's per-edit terms, then its final terms)."""


@dataclasses.dataclass(frozen=True)
class RandomEditorConfig:
    """How the random editor draws its actions."""

    p_terminate: float = 0.15
    """Probability of Terminate when another valid meta-action exists."""
    p_invalid: float = 0.1
    """Probability of an unmasked draw (any meta-action and slot; usually rejected)."""

    def __post_init__(self):
        check_in_range("random.p_terminate", self.p_terminate, 0.0, 1.0)
        check_in_range("random.p_invalid", self.p_invalid, 0.0, 1.0)


class TrainedEditor:
    """A trained editor (:mod:`marl_edit.models.editor_weights`) acting in the AEC env: its actor
    reads the env core's observation (the EditorVecEnv view of it, B = 1) and samples (or, with
    ``greedy``, takes the mode of) the hybrid action, seeded by ``seed``."""

    def __init__(self, path, env, greedy: bool, seed: int):
        import torch

        from marl_edit.models import editor_weights
        from marl_edit.search.editors import actor_editor

        self.env, self.greedy = env, greedy
        self.generator = torch.Generator().manual_seed(seed)
        self.actor, self.checkpoint = editor_weights.load_actor(path, self._obs())
        self._act = actor_editor(self.actor, greedy)

    def _obs(self):
        from tensordict import TensorDict

        obs = self.env.core.observation()
        out = {k: v.float() if v.is_floating_point() else v for k, v in obs.items()}
        return TensorDict(out, batch_size=[1])

    def __call__(self, mask: dict) -> dict:
        import numpy as np

        a = self._act(self._obs(), self.generator)[0]
        params = a[2:].numpy().astype(np.float32)
        return {"meta": int(a[0]), "agent": int(a[1]), "params": params}


class RandomEditor:
    """Masked random editor actions for the AEC env (module docstring): the uniform-random
    editor (:func:`marl_edit.search.editors.random_editor`) on the AEC action mask, seeded by
    ``seed``."""

    def __init__(self, cfg: RandomEditorConfig, num_slots: int, num_params: int, seed: int):
        import torch

        from marl_edit.search.editors import random_editor

        self.cfg = cfg
        self.num_slots = num_slots
        self.generator = torch.Generator().manual_seed(seed)
        self._act = random_editor(num_params, p_terminate=cfg.p_terminate, p_invalid=cfg.p_invalid)

    def __call__(self, mask: dict) -> dict:
        import numpy as np
        import torch

        obs = {
            "meta_mask": torch.as_tensor(np.asarray(mask["meta"]))[None].bool(),
            "agent_mask": torch.as_tensor(np.asarray(mask["agent"]))[None].bool(),
        }
        a = self._act(obs, self.generator)[0]
        params = a[2:].numpy().astype(np.float32)
        return {"meta": int(a[0]), "agent": int(a[1]), "params": params}


def play_episode(env, policy, editor, seed: int | None) -> dict:
    """Play one episode of the AEC env (``env``, reset with ``seed``): ``editor(action_mask)``
    edits until Terminate or L_max edits, then ``policy`` (a :class:`~marl_edit.env.PlannerPolicy`)
    drives; returns its record (edits, terms, n_safe, drive outcome; ``invalid`` with the error
    where the planner raised, returned a non-finite action or was flagged by its checks)."""
    import numpy as np

    from marl_edit.edits.base import Op
    from marl_edit.env.aec import EDIT_TERMS, EDITOR, FINAL_TERMS, PLANNER
    from marl_edit.planners.containment import PlannerTimeoutError

    env.reset(seed=seed)
    terms = dict.fromkeys(EDITOR_TERMS, 0.0)
    edits, final, error = [], {}, None
    while env.agents:
        agent = env.agent_selection
        obs, _, term, trunc, info = env.last()
        if term or trunc:
            env.step(None)
            continue
        if agent == EDITOR:
            action = editor(info["action_mask"])
            env.step(action)
            out = env.infos[EDITOR]
            for k in EDIT_TERMS:
                terms[k] += out["terms"][k]
            op = Op(action["meta"]).name.lower()
            edits.append(
                {
                    "op": op,
                    "agent": action["agent"] if action["meta"] != int(Op.TERMINATE) else -1,
                    "accepted": out["accepted"],
                    "reason": out["reason"],
                }
            )
            continue
        try:  # anything raised by the planner, or a non-finite action, makes it invalid
            action = policy(obs)
            if not np.all(np.isfinite(np.asarray(action, dtype=np.float64))):
                raise ValueError(f"non-finite planner action {action}")
        except PlannerTimeoutError:  # a planner that hangs stops the job (planners.plugin)
            raise
        except Exception as e:  # noqa: BLE001 - counted, reported, never fatal
            error = f"{type(e).__name__}: {e}"
            break
        env.step(action)  # the env's own errors (e.g. a recording that cannot be written) stop
        out = env.infos.get(EDITOR, {})
        if out.get("final"):
            final = out
            for k in FINAL_TERMS:
                terms[k] += out["terms"][k]
    log = env.edit_log
    if log is not None:  # the slot actually edited or filled (AddAgent picks its own)
        for e, rec in zip(edits, log.records, strict=False):
            e["agent"] = rec.slot
    reason = None if error is None else f"the planner raised {error}"
    flags = getattr(policy.planner, "invalid", None)
    if error is None and flags is not None and bool(flags.any()):  # a CheckedPlanner's verdict
        reasons = getattr(policy.planner, "reasons", {})
        error = reason = reasons.get(0, "the planner failed")
    rec = {
        "base": log.base_id if log is not None else None,
        "edits": edits,
        "terms": {k: round(v, 6) for k, v in terms.items()},
        "total": round(sum(terms.values()), 6),
        "n_safe_before": final.get("n_safe_base"),
        "n_safe_after": final.get("n_safe"),
        "collided": final.get("collided"),
        "at_fault": final.get("at_fault"),
        "drive_steps": final.get("drive_steps", env.infos.get(PLANNER, {}).get("step")),
        "invalid": error is not None,
    }
    if error is not None:
        rec["error"] = error
        rec["invalid_reason"] = reason
    return rec
