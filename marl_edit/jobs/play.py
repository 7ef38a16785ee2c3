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

The random editor (:class:`~marl_edit.search.aec.RandomEditor`) draws from the action space with the env's action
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
from marl_edit.config.fields import MAX_EPISODES, check_int
from marl_edit.env.config import EnvConfig, PoolSpec
from marl_edit.jobs import checks, outputs
from marl_edit.jobs.choices import RecordConfig, check_planner
from marl_edit.record.policy import RecordMode
from marl_edit.search.aec import (
    EDITOR_TERMS,
    RandomEditor,
    RandomEditorConfig,
    TrainedEditor,
    play_episode,
)

DEFAULT_CONFIG = Path(__file__).resolve().parents[2] / "configs" / "play.yaml"
"""The YAML file ``marl-edit play`` reads when ``--config`` is not given (if it exists)."""


class EditorKind(enum.Enum):
    """Built-in editors."""

    RANDOM = "random"
    """Masked random actions (:class:`~marl_edit.search.aec.RandomEditor`)."""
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
        check_int("episodes", self.episodes, 1, high=MAX_EPISODES)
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


def _mean(values) -> float | None:
    values = [float(v) for v in values if v is not None]
    return round(math.fsum(values) / len(values), 6) if values else None


def run(cfg: Config) -> dict:
    """Play ``cfg.episodes`` episodes; returns the summary (per-episode records and means).
    ``record`` must be new, empty or a folder of this job (:mod:`marl_edit.jobs.outputs`)."""
    checks.require_device(cfg.env.device)
    rec = cfg.recording
    if rec.dir is None:
        return _play(cfg)
    with outputs.claimed("record", rec.dir, "play") as folder:  # nothing left if it fails
        if any(folder.path.glob("*.rrd")):
            raise ConfigError(
                f"record: {folder.path} holds recordings already; give a new folder (nothing is "
                "overwritten)"
            )
        return _play(cfg)


def _play(cfg: Config) -> dict:
    """:func:`run` with its recording folder (if any) claimed."""
    import torch
    from tqdm import tqdm

    from marl_edit.edits.action import NUM_PARAMS
    from marl_edit.env import EditPlannerAEC, PlannerPolicy
    from marl_edit.planners import load

    torch.manual_seed(cfg.seed)
    rec = cfg.recording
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
        records.append(play_episode(env, policy, editor, cfg.seed if i == 0 else None))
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
