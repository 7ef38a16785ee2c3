"""The edit log of an episode: the ordered decoded edits, JSON-serialisable and replayable.

A record holds what is needed to redo the edit exactly (operation, agent pointer, the raw
parameters in [-1, 1] as float32 values, the edit's seed) and what happened (accepted, reason,
reward terms). :func:`replay` applies the records in order to the base scenario (B = 1) and
returns the final scenario: bit for bit the one the episode produced, whatever the batch it ran
in. Every random draw comes from the record's seed (:mod:`marl_edit.edits.noise`), and every
step is elementwise over rows except the plausibility model's network (Reconfigure's sampled
future, the plausibility reward).

Batch invariance: float32 matrix products round differently with the batch size (the kernel's
blocking changes with B): a Reconfigure future sampled by the float32 CVAE at B = 256 differs
from the same row at B = 1 by up to 3e-5 m (measured). The environment and :func:`replay`
therefore run the model in float64, where the batch-size dependence is ~1e-13 m, and cast the
result to the scenario's float32: identical unless a value lies within ~1e-13 of a float32
rounding boundary (about 1e-8 per value; none differed in tests/env/test_views.py). Replay must use
the episode's plausibility model (the shipped CVAE when ``model`` is None). Float32 parameters
survive JSON exactly (a float32 widened to a Python float prints and parses back to the same
value).
"""

from __future__ import annotations

import dataclasses
import json
import math

import torch

from marl_edit.edits import latent
from marl_edit.edits.action import NUM_PARAMS, HybridAction
from marl_edit.edits.apply import EditConfig, apply_edit
from marl_edit.edits.base import Op, Reason
from marl_edit.edits.latent import LATENT_OP
from marl_edit.errors import InputError
from marl_edit.scenario import Scenario

FORMAT = "marl-edit/edit-log"
VERSION = 1


@dataclasses.dataclass(frozen=True)
class EditRecord:
    """One edit as decoded and applied."""

    op: int
    """Meta-action (:class:`~marl_edit.edits.base.Op` value), -1 if it decoded as invalid, or
    :data:`~marl_edit.edits.latent.LATENT_OP` for a latent edit."""
    agent: int
    """Agent pointer (-1 if invalid)."""
    params: tuple[float, ...]
    """The P raw parameters (float32 values; NaN / inf kept as given)."""
    seed: int
    """The edit's seed."""
    accepted: bool
    reason: int
    """:class:`~marl_edit.edits.base.Reason` value."""
    slot: int = -1
    """Agent slot edited or filled (-1: none)."""
    rewards: dict[str, float] = dataclasses.field(default_factory=dict)
    """Reward terms of this edit (by name)."""

    def to_json(self) -> dict:
        def num(x: float):  # JSON has no NaN / inf: keep them as strings
            return x if math.isfinite(x) else repr(x)

        d = dataclasses.asdict(self)
        d["params"] = [num(float(x)) for x in self.params]
        d["rewards"] = {k: num(float(v)) for k, v in self.rewards.items()}
        if self.op == LATENT_OP:
            d["op_name"] = "LATENT"
        else:
            d["op_name"] = Op(self.op).name if 0 <= self.op < len(Op) else "INVALID"
        d["reason_name"] = Reason(self.reason).name
        return d

    @staticmethod
    def from_json(d: dict, where: str = "edit record") -> EditRecord:
        try:
            params = tuple(float(x) for x in d["params"])
            return EditRecord(
                op=int(d["op"]),
                agent=int(d["agent"]),
                params=params,
                seed=int(d["seed"]),
                accepted=bool(d["accepted"]),
                reason=int(d["reason"]),
                slot=int(d.get("slot", -1)),
                rewards={str(k): float(v) for k, v in d.get("rewards", {}).items()},
            )
        except (KeyError, TypeError, ValueError) as e:
            raise InputError(f"{where}: bad or missing field ({e})") from None


@dataclasses.dataclass(frozen=True)
class EditLog:
    """The edits of one episode on one base scenario."""

    base_id: str
    records: tuple[EditRecord, ...] = ()

    def append(self, record: EditRecord) -> EditLog:
        return dataclasses.replace(self, records=(*self.records, record))

    def to_json(self) -> str:
        doc = {
            "format": FORMAT,
            "version": VERSION,
            "base_id": self.base_id,
            "edits": [r.to_json() for r in self.records],
        }
        return json.dumps(doc, indent=1, allow_nan=False)

    @staticmethod
    def from_json(text: str, where: str = "edit log") -> EditLog:
        try:
            doc = json.loads(text)
        except json.JSONDecodeError as e:
            raise InputError(f"{where}: not JSON ({e})") from None
        if not isinstance(doc, dict) or doc.get("format") != FORMAT:
            raise InputError(f"{where}: field 'format' must be {FORMAT!r}")
        if doc.get("version") != VERSION:
            raise InputError(
                f"{where}: field 'version' is {doc.get('version')!r}, expected {VERSION}"
            )
        edits = doc.get("edits")
        if not isinstance(edits, list):
            raise InputError(f"{where}: field 'edits' must be a list")
        recs = tuple(EditRecord.from_json(e, f"{where}: edits[{i}]") for i, e in enumerate(edits))
        return EditLog(str(doc.get("base_id", "")), recs)


def records_of(action: HybridAction, seed: torch.Tensor, result, rewards=None) -> list[EditRecord]:
    """One record per row of a batched edit (``result`` an EditResult); ``rewards`` an optional
    {name: [B] tensor} of this edit's reward terms."""
    rows = []
    params = action.params.to(torch.float32).cpu().tolist()
    terms = {k: v.detach().double().cpu().tolist() for k, v in (rewards or {}).items()}
    for b in range(action.batch_size):  # host-side bookkeeping, not the step's tensor work
        rows.append(
            EditRecord(
                op=int(action.meta[b]),
                agent=int(action.agent[b]),
                params=tuple(params[b]),
                seed=int(seed[b]),
                accepted=bool(result.accepted[b]),
                reason=int(result.reason[b]),
                slot=int(result.agent[b]),
                rewards={k: v[b] for k, v in terms.items()},
            )
        )
    return rows


def replay(base: Scenario, log: EditLog, cfg: EditConfig = EditConfig(), *, model=None) -> Scenario:
    """Apply the log's edits in order to ``base`` (B = 1); returns the final scenario."""
    return replay_steps(base, log, cfg, model=model)[-1]


def replay_steps(
    base: Scenario, log: EditLog, cfg: EditConfig = EditConfig(), *, model=None
) -> list[Scenario]:
    """``base`` (B = 1), then the scenario after each record up to the first Terminate (a
    rejected edit or Terminate leaves it unchanged): ``1 + len(records)`` scenarios at most.
    A record the environment refused after the edit (``Reason.NO_SAFE_ANCHOR``) is not applied;
    every other record is re-applied, so a replay also checks that the edits reproduce. A
    latent edit (``op`` = :data:`~marl_edit.edits.latent.LATENT_OP`) is re-applied by
    :func:`marl_edit.edits.latent.apply` with its params as eps_z, eps_d = 0, ``model`` (the
    shipped CVAE in float64 if None) and ``cfg.reconfigure``'s kinematic check."""
    if base.batch_size != 1:
        raise InputError(f"replay: the base scenario must have B = 1, got {base.batch_size}")
    scenes = [base]
    for r in log.records:
        if r.op == Op.TERMINATE:
            scenes.append(scenes[-1])
            break
        if r.reason == Reason.NO_SAFE_ANCHOR:  # refused by the env after the edit: no change
            scenes.append(scenes[-1])
            continue
        if r.op == LATENT_OP:  # eps_z = the params, eps_d = 0 (marl_edit.edits.latent)
            eps_z = torch.tensor([r.params], dtype=torch.float64)
            agent = torch.tensor([r.agent], dtype=torch.long)
            res = latent.apply(scenes[-1], agent, eps_z, None, model, cfg.reconfigure)
            scenes.append(res.scenario)
            continue
        p = list(r.params)[:NUM_PARAMS] + [0.0] * max(0, NUM_PARAMS - len(r.params))
        action = HybridAction(
            torch.tensor([r.op], dtype=torch.long),
            torch.tensor([r.agent], dtype=torch.long),
            torch.tensor([p], dtype=torch.float32),
        )
        seed = torch.tensor([r.seed])
        scenes.append(apply_edit(scenes[-1], action, cfg, seed=seed, model=model).scenario)
    return scenes
