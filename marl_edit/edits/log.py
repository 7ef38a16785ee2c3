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

Reading checks every field (:meth:`EditRecord.from_json`, :meth:`EditLog.from_json`) and
:func:`replay_steps` checks the records against the scene (:meth:`EditLog.check`) before it
applies any: a log that cannot be applied is an :class:`~marl_edit.errors.InputError` naming
the file, the field (``edits[3].agent``) and the value, never a traceback from inside an edit.
"""

from __future__ import annotations

import dataclasses
import json
import math

import torch

from marl_edit.edits import latent
from marl_edit.edits.action import NUM_PARAMS, OP_MODULES, HybridAction
from marl_edit.edits.apply import EditConfig, apply_edit
from marl_edit.edits.base import Op, Reason
from marl_edit.edits.latent import LATENT_OP
from marl_edit.edits.reconfigure import default_model
from marl_edit.errors import InputError, short_repr
from marl_edit.scenario import Scenario

FORMAT = "marl-edit/edit-log"
VERSION = 1
OP_CODES = (-1, *(int(o) for o in Op), LATENT_OP)
"""The op codes a record may hold: -1 (decoded as invalid), an :class:`~marl_edit.edits.base.Op`
value, :data:`~marl_edit.edits.latent.LATENT_OP`."""
POINTER_OPS = (int(Op.PERTURB), int(Op.RECONFIGURE), LATENT_OP)
"""Op codes whose agent pointer names the agent edited: accepted, it is a slot >= 1 (the
operation refuses -1, the AV and slots past the scene's)."""
NON_FINITE = {"nan": math.nan, "inf": math.inf, "-inf": -math.inf}
"""How :meth:`EditRecord.to_json` writes a parameter or reward that is not finite (JSON has no
NaN or Infinity)."""
MAX_RECORDS = 4096
"""Most records a log may hold (the environment writes at most ``EnvConfig.max_edits`` <= 255,
a search method one per agent it edits)."""
MAX_LATENT_PARAMS = 4096
"""Most parameters (eps_z values) a latent record may hold; :func:`replay_steps` requires the
model's z_dim."""
INT64 = (-(2**63), 2**63 - 1)
"""The range of a seed, an agent pointer or a slot (they become torch.long)."""
PARAM_TOL = 1e-6
"""Rounding allowed past [-1, 1] (:func:`~marl_edit.edits.base.finite_params`)."""
WRITTEN_NUMBER = "a finite number (the log writes a non-finite one as 'nan', 'inf' or '-inf')"
"""What a parameter or reward must be, as an error line says it."""


def _slots(n_agents: int) -> str:
    """An agent pointer's or slot's range, as an error line says it."""
    return f"a whole number -1..{n_agents - 1} (-1: none; the scene has {n_agents} agent slots)"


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
    def from_json(
        d: dict, where: str = "edit record", field: str = "", n_agents: int | None = None
    ) -> EditRecord:
        """A record from its JSON form (:meth:`to_json`), checked: an :class:`InputError` names
        ``where``, the field (``field.op``; ``field`` the record's own name, e.g. ``edits[3]``)
        and the value.

        ``op`` one of :data:`OP_CODES`; ``agent`` and ``slot`` whole numbers from -1 (none) to
        ``n_agents`` - 1 (the scene's slots; where None, to the int64 limit); ``seed`` a whole
        number 0 .. 2^63 - 1; ``accepted`` a boolean, true exactly when ``reason`` (a
        :class:`~marl_edit.edits.base.Reason` value) is 0 (OK); ``params`` a list of
        :data:`~marl_edit.edits.action.NUM_PARAMS` numbers (a latent edit: 1 ..
        :data:`MAX_LATENT_PARAMS`), a non-finite one written as in :data:`NON_FINITE`;
        ``rewards`` a mapping of names to numbers. An accepted edit read only finite parameters
        in [-1, 1] (a latent edit: finite) and, for an op of :data:`POINTER_OPS`, names an agent
        slot >= 1: an operation accepts nothing else, so a record that says otherwise was
        changed after it was written."""

        def name(key: str) -> str:
            return f"{field}.{key}" if field else key

        def bad(key: str, v, expected: str) -> InputError:
            return InputError(
                f"{where}: field {name(key)!r} is {short_repr(v)}, expected {expected}"
            )

        def whole(key: str, low: int, high: int, expected: str) -> int:
            v = d.get(key, -1)
            if type(v) is not int or not low <= v <= high:
                raise bad(key, v, expected)
            return v

        def number(key: str, v) -> float:
            if type(v) in (int, float) and math.isfinite(v):
                return float(v)
            if isinstance(v, str) and v in NON_FINITE:
                return NON_FINITE[v]
            raise bad(key, v, WRITTEN_NUMBER)

        if not isinstance(d, dict):
            raise InputError(
                f"{where}: field {field or 'record'!r} is {short_repr(d)}, expected a mapping"
            )
        for key in ("op", "agent", "params", "seed", "accepted", "reason"):
            if key not in d:
                raise InputError(f"{where}: field {name(key)!r} is missing")
        op = d["op"]
        if type(op) is not int or op not in OP_CODES:
            raise bad(
                "op",
                op,
                f"an op code: -1 (invalid), {', '.join(f'{int(o)} ({o.name})' for o in Op)} or "
                f"{LATENT_OP} (LATENT)",
            )
        if n_agents is None:
            top, slots = INT64[1], "a whole number >= -1 (-1: none)"
        else:
            top, slots = n_agents - 1, _slots(n_agents)
        agent, slot = whole("agent", -1, top, slots), whole("slot", -1, top, slots)
        seed = whole("seed", 0, INT64[1], "a whole number 0..2^63 - 1")
        reason = d["reason"]
        if type(reason) is not int or not 0 <= reason < len(Reason):
            raise bad("reason", reason, f"a reason code 0..{len(Reason) - 1}")
        accepted = d["accepted"]
        if not isinstance(accepted, bool):
            raise bad("accepted", accepted, "true or false")
        if accepted != (reason == Reason.OK):
            raise InputError(
                f"{where}: field {name('accepted')!r} is {str(accepted).lower()} with reason "
                f"{reason} ({Reason(reason).name}): an edit is accepted exactly when its reason "
                "is 0 (OK)"
            )
        raw = d["params"]
        count = (1, MAX_LATENT_PARAMS) if op == LATENT_OP else (NUM_PARAMS, NUM_PARAMS)
        if not isinstance(raw, list) or not count[0] <= len(raw) <= count[1]:
            what = short_repr(raw) if not isinstance(raw, list) else f"a list of {len(raw)}"
            want = f"{count[0]}..{count[1]}" if count[0] != count[1] else f"{count[0]}"
            raise InputError(
                f"{where}: field {name('params')!r} is {what}, expected a list of {want} "
                f"numbers for op {op}"
            )
        params = tuple(number(f"params[{j}]", x) for j, x in enumerate(raw))
        if accepted and op == -1:
            raise InputError(
                f"{where}: field {name('accepted')!r} is true for op -1 (an action that decoded "
                "as invalid), which no operation accepts"
            )
        if accepted:
            used = len(params) if op == LATENT_OP else OP_MODULES[Op(op)].NUM_PARAMS
            for j, x in enumerate(params[:used]):
                if not math.isfinite(x) or (op != LATENT_OP and abs(x) > 1 + PARAM_TOL):
                    raise InputError(
                        f"{where}: field {name(f'params[{j}]')!r} is {short_repr(x)} in an "
                        "accepted edit, expected a finite number"
                        + ("" if op == LATENT_OP else " in [-1, 1]")
                        + " (an operation accepts no other)"
                    )
            if op in POINTER_OPS and agent < 1:
                raise InputError(
                    f"{where}: field {name('agent')!r} is {agent} in an accepted edit of op "
                    f"{op}, expected an agent slot >= 1 (the operation accepts no other)"
                )
        rewards = d.get("rewards", {})
        if not isinstance(rewards, dict):
            raise bad("rewards", rewards, "a mapping of names to numbers")
        terms = {str(k): number(f"rewards.{k}", v) for k, v in rewards.items()}
        return EditRecord(op, agent, params, seed, accepted, reason, slot, terms)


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
    def from_json(text: str, where: str = "edit log", n_agents: int | None = None) -> EditLog:
        """A log from its JSON text (:meth:`to_json`), every record checked
        (:meth:`EditRecord.from_json`; its agent pointer and slot against a scene of
        ``n_agents`` agent slots where given). An :class:`InputError` names ``where`` (the
        file), the field and the value."""
        try:
            doc = json.loads(text)
        except (json.JSONDecodeError, RecursionError) as e:
            raise InputError(f"{where}: not JSON ({e})") from None
        if not isinstance(doc, dict) or doc.get("format") != FORMAT:
            raise InputError(f"{where}: field 'format' must be {FORMAT!r}")
        if type(doc.get("version")) is not int or doc.get("version") != VERSION:
            raise InputError(
                f"{where}: field 'version' is {short_repr(doc.get('version'))}, expected {VERSION}"
            )
        base_id = doc.get("base_id", "")
        if not isinstance(base_id, str):
            raise InputError(
                f"{where}: field 'base_id' is {short_repr(base_id)}, expected a string"
            )
        edits = doc.get("edits")
        if not isinstance(edits, list):
            raise InputError(f"{where}: field 'edits' must be a list")
        if len(edits) > MAX_RECORDS:
            raise InputError(
                f"{where}: field 'edits' holds {len(edits)} records, expected at most {MAX_RECORDS}"
            )
        recs = tuple(
            EditRecord.from_json(e, where, f"edits[{i}]", n_agents) for i, e in enumerate(edits)
        )
        return EditLog(base_id, recs)

    def check(self, n_agents: int, where: str = "edit log") -> EditLog:
        """Refuse (:class:`InputError` naming ``where`` and the field) a record that cannot be
        applied to a scene of ``n_agents`` agent slots: an op code not in :data:`OP_CODES`, an
        agent pointer or slot outside -1 .. n_agents - 1, a seed outside int64 (records built in
        code, not read: :meth:`from_json` checks more). Returns self."""
        for i, r in enumerate(self.records):
            for key, v, ok, expected in (
                ("op", r.op, r.op in OP_CODES, f"one of {list(OP_CODES)}"),
                ("agent", r.agent, -1 <= r.agent < n_agents, _slots(n_agents)),
                ("slot", r.slot, -1 <= r.slot < n_agents, _slots(n_agents)),
                ("seed", r.seed, INT64[0] <= r.seed <= INT64[1], "a whole number (int64)"),
            ):
                if type(v) is not int or not ok:
                    raise InputError(
                        f"{where}: field 'edits[{i}].{key}' is {short_repr(v)}, expected {expected}"
                    )
        return self


def records_of(action: HybridAction, seed: torch.Tensor, result, rewards=None) -> list[EditRecord]:
    """One record per row of a batched edit (``result`` an EditResult); ``rewards`` an optional
    {name: [B] tensor} of this edit's reward terms."""
    params = action.params.to(torch.float32).cpu().tolist()
    terms = {k: v.detach().double().cpu().tolist() for k, v in (rewards or {}).items()}
    # One host copy per field (not one tensor read per row and field): host-side bookkeeping.
    ops, agents, seeds, accepted, reasons, slots = (
        t.cpu().tolist()
        for t in (action.meta, action.agent, seed, result.accepted, result.reason, result.agent)
    )
    return [
        EditRecord(
            op=int(ops[b]),
            agent=int(agents[b]),
            params=tuple(params[b]),
            seed=int(seeds[b]),
            accepted=bool(accepted[b]),
            reason=int(reasons[b]),
            slot=int(slots[b]),
            rewards={k: v[b] for k, v in terms.items()},
        )
        for b in range(action.batch_size)
    ]


def replay(
    base: Scenario, log: EditLog, cfg: EditConfig = EditConfig(), *, model=None, where="edit log"
) -> Scenario:
    """Apply the log's edits in order to ``base`` (B = 1); returns the final scenario."""
    return replay_steps(base, log, cfg, model=model, where=where)[-1]


def replay_steps(
    base: Scenario,
    log: EditLog,
    cfg: EditConfig = EditConfig(),
    *,
    model=None,
    where: str = "edit log",
) -> list[Scenario]:
    """``base`` (B = 1), then the scenario after each record up to the first Terminate (a
    rejected edit or Terminate leaves it unchanged): ``1 + len(records)`` scenarios at most.
    A record the environment refused after the edit (``Reason.NO_SAFE_ANCHOR``) is not applied;
    every other record is re-applied, so a replay also checks that the edits reproduce. A
    latent edit (``op`` = :data:`~marl_edit.edits.latent.LATENT_OP`) is re-applied by
    :func:`marl_edit.edits.latent.apply` with its params as eps_z, eps_d = 0, ``model`` (the
    shipped CVAE in float64 if None) and ``cfg.reconfigure``'s kinematic check. The records are
    checked against ``base`` first (:meth:`EditLog.check`; a latent edit's params count against
    the model's z_dim): an :class:`InputError` names ``where`` and the record's field."""
    if base.batch_size != 1:
        raise InputError(f"replay: the base scenario must have B = 1, got {base.batch_size}")
    log.check(base.num_agents, where)
    scenes = [base]
    for i, r in enumerate(log.records):
        if r.op == Op.TERMINATE:
            scenes.append(scenes[-1])
            break
        if r.reason == Reason.NO_SAFE_ANCHOR:  # refused by the env after the edit: no change
            scenes.append(scenes[-1])
            continue
        if r.op == LATENT_OP:  # eps_z = the params, eps_d = 0 (marl_edit.edits.latent)
            m = model if model is not None else default_model(base.device)  # as latent.apply
            z_dim = getattr(getattr(m, "config", None), "z_dim", len(r.params))
            if len(r.params) != z_dim:
                raise InputError(
                    f"{where}: field 'edits[{i}].params' holds {len(r.params)} values, expected "
                    f"the latent edit's model's z_dim = {z_dim}"
                )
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
