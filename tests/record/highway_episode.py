"""A real highway episode (EditorCore, IDM planner), played once and written by the recorder."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import torch

from marl_edit.edits.action import NUM_PARAMS, HybridAction
from marl_edit.edits.base import Op
from marl_edit.env import EditorCore, EnvConfig
from marl_edit.planners import IDMPlanner
from marl_edit.record import EpisodeRecorder, outcome_label, recording_name
from marl_edit.risk import AnchorRisk
from marl_edit.scenario import Scenario
from marl_edit.sim.rollout import Rollout, rollout

ACTIONS = ((Op.PERTURB, 2), (Op.ADD, 0), (Op.PERTURB, 0), (Op.UNDRIVABLE, 0), (Op.TERMINATE, 0))
"""Perturb agent 2, add a car, a rejected edit (the AV), a region, terminate."""


@dataclasses.dataclass
class Episode:
    scenario_id: str
    scenarios: list[Scenario]
    """Base, then the scenario after each edit (B = 1)."""
    steps: list
    """StepResult of each edit."""
    risks: list
    """RiskResult of each scenario in :attr:`scenarios`."""
    records: tuple
    """The episode's EditRecords."""
    drive_scenario: Scenario
    drive: Rollout


def make_core() -> EditorCore:
    cfg = EnvConfig(pool="highway", pool_size=4, num_envs=1, keep_logs=True, max_edits=5)
    return EditorCore(cfg, IDMPlanner())


def play(core: EditorCore, actions=ACTIONS) -> Episode:
    """Play ``actions`` (B = 1) to the episode's end; the planner drives the final scenario."""
    risk = AnchorRisk()
    sc = core.scenario
    sid = core._base_id(int(core.base_index[0]))
    scenarios, steps, risks = [sc], [], [risk(sc)]
    for op, agent in actions:
        params = torch.zeros(1, NUM_PARAMS)
        if op == Op.UNDRIVABLE:  # 25 m ahead, one lane width (4 m) aside: outside the AV's
            params[0, 1] = 1.0  # stopping path (straight ahead it would be refused)
        a = HybridAction(torch.tensor([int(op)]), torch.tensor([agent]), params)
        r = core.step(a)
        steps.append(r)
        sc = r.final_scenario if bool(r.done[0]) else core.scenario
        scenarios.append(sc)
        risks.append(risk(sc))
        if bool(r.done[0]):
            break
    log = steps[-1].finished_logs[0]
    drive = rollout(sc, core.planner, traffic=core.traffic)
    return Episode(sid, scenarios, steps, risks, log.records, sc, drive)


def stopped_car_ahead(ep: Episode, planner, traffic) -> Episode:
    """The same episode, but agent 1 stands still 4 m ahead of the AV: the drive collides."""
    sc = ep.drive_scenario
    t = sc.t_now
    xy, yaw, speed, valid = (
        x.clone() for x in (sc.agent_xy, sc.agent_yaw, sc.agent_speed, sc.agent_valid)
    )
    xy[0, 1, :] = sc.agent_xy[0, 0, t] + torch.stack(
        [sc.agent_size[0, 0, 0] + 4.0, torch.tensor(0.0)]
    )
    yaw[0, 1, :], speed[0, 1, :], valid[0, 1, :] = sc.agent_yaw[0, 0, t], 0.0, True
    sc = sc.replace(agent_xy=xy, agent_yaw=yaw, agent_speed=speed, agent_valid=valid)
    return dataclasses.replace(ep, drive_scenario=sc, drive=rollout(sc, planner, traffic=traffic))


def meta_of(ep: Episode, episode: int) -> dict[str, str]:
    return {
        "source": "highway",
        "scenario_id": ep.scenario_id,
        "seed": "0",
        "config_hash": "test",
        "planner": "idm",
        "episode": str(episode),
    }


def write(
    ep: Episode, folder: Path, episode: int, name: str | None = None, keep=None
) -> Path | None:
    """Record ``ep`` into ``folder`` (named by :func:`recording_name` unless ``name``); ``keep``
    (a RecordingPolicy) decides at the end whether the file stays."""
    d = ep.drive
    label = outcome_label(bool(d.collided[0]), bool(d.collided_at_fault[0]))
    final = folder / (name or recording_name(ep.scenario_id, episode, label))
    with EpisodeRecorder(folder / f"episode{episode}.rrd", meta=meta_of(ep, episode)) as rec:
        rec.base(ep.scenarios[0], risk=ep.risks[0])
        for k, record in enumerate(ep.records):
            rec.edit(k, ep.scenarios[k + 1], record, risk=ep.risks[k + 1])
        rec.drive(d, ep.drive_scenario)
        kept = True if keep is None else keep.should_record(episode, bool(d.collided[0]))
        out = rec.close(path=final, keep=kept)
    return out
