"""``marl-edit play``: AEC episodes of a (random) editor followed by a frozen planner's drive.

Each episode runs the PettingZoo AEC env (:func:`marl_edit.env.aec_env`, B = 1): the editor
edits a base scenario of the pool until it plays Terminate or has made L_max edits, then the
planner drives the edited scene closed-loop through :class:`~marl_edit.env.PlannerPolicy`.
The summary has every episode's edits (operation, agent slot, accepted or the rejection
reason), its editor reward terms, the safe anchors before / after (``n_safe``) and the drive's
outcome, plus the means over the episodes. An exception raised inside the planner (its ``act``
or a non-finite action) ends that episode as *invalid*: counted, never fatal. A plug-in planner
(``--planner file.py:Class``) is checked by :class:`~marl_edit.planners.CheckedPlanner`, which
drives a failing step with a hard brake: its drive ends, and the episode is invalid too. Invalid
episodes are left out of the means and rates.

The random editor (:class:`RandomEditor`) draws from the action space with the env's action
mask (``infos["editor"]["action_mask"]``): with probability ``p_invalid`` an unmasked draw
(any meta-action, any slot: exercises the rejections), otherwise a valid meta-action (Terminate
with probability ``p_terminate``, else uniform over the other valid ones) and a valid agent slot;
parameters are uniform in [-1, 1]. It is seeded from ``seed``, as is the env, so a seed gives
identical summaries.
"""

from __future__ import annotations

import dataclasses
import enum
import math
import sys
from pathlib import Path

from marl_edit.config import ConfigError
from marl_edit.config.fields import check_in_range, check_int
from marl_edit.env.config import EnvConfig, PoolSpec
from marl_edit.jobs import checks
from marl_edit.jobs.choices import RecordConfig, check_planner
from marl_edit.record.policy import RecordMode

DEFAULT_CONFIG = Path(__file__).resolve().parents[2] / "configs" / "play.yaml"
"""The YAML file ``marl-edit play`` reads when ``--config`` is not given (if it exists)."""
EDITOR_TERMS = ("plausibility", "feasibility", "commonsense", "risk", "collision")
"""The editor's reward terms (the AEC env's per-edit terms, then its final terms)."""


class EditorKind(enum.Enum):
    """Built-in editors."""

    RANDOM = "random"
    """Masked random actions (:class:`RandomEditor`)."""
    DEFAULT = "default"
    """The shipped trained editor (``marl-edit train``, highway pool, IDM planner)."""


def editor_spec(text: str) -> str:
    """``random``, ``default`` or an editor checkpoint file; anything else is refused."""
    if text in (EditorKind.RANDOM.value, EditorKind.DEFAULT.value):
        return text
    if not Path(text).expanduser().is_file():
        raise ConfigError(f"editor: {text!r} is not random, default or an editor checkpoint file")
    return text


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


@dataclasses.dataclass(frozen=True)
class Config:
    """Play AEC episodes: a random editor edits, then a frozen planner drives the result."""

    scenarios: str | None = None
    """Scenario pool: highway | merge | intersection | commonroad:PATH; None = env.pool."""
    editor: str = "random"
    """random | default (the shipped trained editor) | a checkpoint of ``marl-edit train``."""
    greedy: bool = False
    """A trained editor's mode (argmax meta-action and pointer, Gaussian mean), not samples."""
    planner: str = "idm"
    """Frozen AV planner driving the edited scenes: idm | log | package.module:Class |
    path/to/file.py:Class (a plug-in, :mod:`marl_edit.planners.plugin`)."""
    episodes: int = 4
    """Episodes to play."""
    seed: int = 0
    """Seed of the env (base draws, edit seeds) and of the editor's random draws."""
    quiet: bool = False
    """No progress bar on stderr."""
    random: RandomEditorConfig = RandomEditorConfig()
    """The random editor."""
    env: EnvConfig = EnvConfig()
    """The editing environment (num_envs is ignored: the AEC env has B = 1)."""
    record: str | None = None
    """Write every episode (or those of ``recording.mode``) as a Rerun .rrd into this folder."""
    recording: RecordConfig = RecordConfig()
    """Which episodes are recorded and where (``--record DIR`` sets the folder, and mode
    ``every`` if the mode is off)."""

    def __post_init__(self):
        editor_spec(self.editor)
        check_planner("planner", self.planner)
        check_int("episodes", self.episodes, 1)
        check_int("seed", self.seed, 0)
        if self.scenarios is not None:
            try:
                PoolSpec.parse(self.scenarios)
            except ConfigError as e:
                msg = str(e).replace("EnvConfig.pool is ", "").replace("EnvConfig.pool ", "")
                raise ConfigError(f"scenarios: {msg}") from None
            object.__setattr__(self, "env", dataclasses.replace(self.env, pool=self.scenarios))
        if self.record is not None:
            if not str(self.record).strip():
                raise ConfigError("record: give a folder, got an empty string")
            mode = self.recording.mode
            mode = RecordMode.EVERY if mode is RecordMode.OFF else mode
            rec = dataclasses.replace(self.recording, mode=mode, dir=str(self.record))
            object.__setattr__(self, "recording", rec)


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
    """Masked random editor actions for the AEC env (module docstring)."""

    def __init__(self, cfg: RandomEditorConfig, num_slots: int, num_params: int, seed: int):
        import numpy as np

        self.cfg = cfg
        self.num_slots = num_slots
        self.num_params = num_params
        self.rng = np.random.default_rng([seed, 1])

    def __call__(self, mask: dict) -> dict:
        import numpy as np

        from marl_edit.edits.base import Op

        rng, cfg = self.rng, self.cfg
        params = rng.uniform(-1.0, 1.0, self.num_params).astype(np.float32)
        if rng.random() < cfg.p_invalid:
            meta = int(rng.integers(len(Op)))
            agent = int(rng.integers(self.num_slots))
            return {"meta": meta, "agent": agent, "params": params}
        metas = [int(m) for m in np.flatnonzero(mask["meta"]) if int(m) != int(Op.TERMINATE)]
        if not metas or rng.random() < cfg.p_terminate:
            meta = int(Op.TERMINATE)
        else:
            meta = metas[int(rng.integers(len(metas)))]
        agents = np.flatnonzero(mask["agent"])
        agent = int(agents[int(rng.integers(len(agents)))]) if len(agents) else 0
        return {"meta": meta, "agent": agent, "params": params}


def _episode(env, policy, editor, seed: int | None) -> dict:
    """Play one episode; returns its record (edits, terms, n_safe, drive outcome)."""
    import numpy as np

    from marl_edit.edits.base import Op
    from marl_edit.env.aec import EDIT_TERMS, EDITOR, FINAL_TERMS, PLANNER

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


def _mean(values) -> float | None:
    values = [float(v) for v in values if v is not None]
    return round(math.fsum(values) / len(values), 6) if values else None


def run(cfg: Config) -> dict:
    """Play ``cfg.episodes`` episodes; returns the summary (per-episode records and means)."""
    import torch
    from tqdm import tqdm

    from marl_edit.edits.action import NUM_PARAMS
    from marl_edit.env import EditPlannerAEC, PlannerPolicy
    from marl_edit.planners import load

    checks.require_device(cfg.env.device)
    torch.manual_seed(cfg.seed)
    rec = cfg.recording
    if rec.dir is not None:
        folder = checks.writable("record", Path(rec.dir), folder=True)
        if folder.is_dir() and any(folder.glob("*.rrd")):
            raise ConfigError(
                f"record: {folder} holds recordings already; give a new folder (nothing is "
                "overwritten)"
            )
    planner = load(cfg.planner, cfg.env.device)
    env = EditPlannerAEC(cfg.env, planner, record=rec.policy, record_dir=rec.dir)
    policy = PlannerPolicy(env.planner, env)
    if cfg.editor == EditorKind.RANDOM.value:
        editor = RandomEditor(cfg.random, env.num_slots, NUM_PARAMS, cfg.seed)
    else:
        from marl_edit.search.editors import checkpoint_path

        editor = TrainedEditor(checkpoint_path(cfg.editor), env, cfg.greedy, cfg.seed)
    records = []
    for i in tqdm(range(cfg.episodes), desc="play", unit="ep", file=sys.stderr, disable=cfg.quiet):
        records.append(_episode(env, policy, editor, cfg.seed if i == 0 else None))
        if env.recorder is not None and env.last_recording is not None:
            records[-1]["recording"] = str(env.last_recording)
            env.last_recording = None
    valid = [r for r in records if not r["invalid"]]
    n_valid = max(len(valid), 1)
    return {
        "scenarios": str(cfg.env.pool_spec),
        "editor": cfg.editor,
        "planner": cfg.planner,
        "seed": cfg.seed,
        "episodes": cfg.episodes,
        "edits": sum(len(r["edits"]) for r in records),
        "accepted_edits": sum(
            e["accepted"] for r in records for e in r["edits"] if e["op"] != "terminate"
        ),
        "mean_terms": {k: _mean(r["terms"][k] for r in valid) for k in EDITOR_TERMS},
        "mean_total": _mean(r["total"] for r in valid),
        "mean_n_safe_before": _mean(r["n_safe_before"] for r in valid),
        "mean_n_safe_after": _mean(
            r["n_safe_after"] for r in valid if (r["n_safe_after"] or 0) >= 0
        ),
        "collision_rate": round(sum(bool(r["collided"]) for r in valid) / n_valid, 6),
        "at_fault_rate": round(sum(bool(r["at_fault"]) for r in valid) / n_valid, 6),
        "invalid_episodes": len(records) - len(valid),
        "recordings": [str(p) for p in env.recorder.written] if env.recorder is not None else [],
        "recordings_dir": str(env.recorder.folder) if env.recorder is not None else None,
        "per_episode": records,
    }


def _edit_text(k: int, e: dict) -> str:
    who = f" agent {e['agent']}" if e["agent"] >= 0 else ""
    verdict = "accepted" if e["accepted"] else f"rejected ({e['reason']})"
    return f"    edit {k}: {e['op']}{who} {verdict}"


def report(s: dict) -> str:
    """The summary as the lines ``marl-edit play`` prints."""

    def num(x) -> str:
        return "-" if x is None else f"{x:.3f}"

    lines = [
        f"{s['scenarios']}: {s['episodes']} episodes, seed {s['seed']}, editor {s['editor']}, "
        f"planner {s['planner']}"
    ]
    for i, r in enumerate(s["per_episode"]):
        lines.append(f"  episode {i} (base {r['base']}): {len(r['edits'])} edits")
        lines += [_edit_text(k, e) for k, e in enumerate(r["edits"])]
        terms = ", ".join(f"{k} {v:+.3f}" for k, v in r["terms"].items())
        lines.append(f"    reward: {terms}; total {r['total']:+.3f}")
        if r["invalid"]:
            why = r.get("invalid_reason") or f"the planner raised {r['error']}"
            lines.append(f"    INVALID: {why}")
            continue
        drive = "collided" if r["collided"] else "no collision"
        if r["collided"]:
            drive += " (at fault)" if r["at_fault"] else " (not at fault)"
        lines.append(
            f"    n_safe {r['n_safe_before']} -> {r['n_safe_after']}; planner {drive} "
            f"in {r['drive_steps']} steps"
        )
    mt = s["mean_terms"]
    lines += [
        f"  totals: {s['edits']} edits ({s['accepted_edits']} accepted, Terminate excluded), "
        f"{s['invalid_episodes']} invalid episodes",
        "  mean reward: "
        + ", ".join(f"{k} {num(v)}" for k, v in mt.items())
        + f"; total {num(s['mean_total'])}",
        f"  mean n_safe {num(s['mean_n_safe_before'])} -> {num(s['mean_n_safe_after'])}; "
        f"collision rate {s['collision_rate']:.3f}, at fault {s['at_fault_rate']:.3f}",
    ]
    if s.get("recordings_dir"):
        lines.append(f"  recordings: {len(s['recordings'])} files in {s['recordings_dir']}")
    return "\n".join(lines)
