"""Writes one editing episode to a Rerun ``.rrd`` file, with no viewer.

    with EpisodeRecorder(path, meta={"source": ..., "scenario_id": ..., "seed": ...}) as rec:
        rec.base(scenario, risk=risk_of_base)                  # edit_step 0
        for k, record in enumerate(log.records):
            rec.edit(k, scenario_after_k, record, risk=risk_k)  # edit_step k + 1
        rec.drive(rollout_of_final, final_scenario)             # on the last edit_step
    # -> ``path`` appears only now (written as ``path + ".part"``, renamed on close)

Timelines (nothing else: rerun's ``log_time`` / ``log_tick`` are switched off and the recording
properties, which hold a wall-clock start time, are not sent):

- ``edit_step`` (sequence): 0 = the base scenario, k + 1 = the state after edit k;
- ``sim_time`` (duration [s]): logged step t of the scenario at t * dt (dt = ``scenario.dt``),
  the planner's drive step h at (t_now + h) * dt.

Entities (colours in :mod:`marl_edit.record.palette`; boxes are closed 5-point LineStrips2D since
``Boxes2D`` cannot rotate):

- ``meta`` (static TextDocument, JSON): the caller's metadata + ``version`` (the package's);
- ``world/lanes`` (static), ``world/regions`` (per edit_step): lane centrelines, undrivable
  regions as closed polygons;
- ``world/agents/<slot>``: the agent's box per sim_time over its logged window (on sim_time
  alone, re-logged only when an edit changed it: the sim_time view shows the final scene);
  colour = original / perturbed / added / reconfigured, magenta for the agent the AV hit;
- ``world/now``: every agent's box at t_now per edit_step (``class_ids`` = slots), the hit
  agent magenta and thick; ``world/paths``: every agent's future centre path (one
  entity: each entity costs a chunk of ~3 kB, one per agent would double the file);
- ``world/av``: the AV box at t_now per edit_step (green with a safe anchor left, red
  without), its logged track per sim_time; ``world/av/anchors/<m>``: each existing anchor path, green safe / red unsafe;
- ``world/av/rollout``: the path the planner drove; ``world/av/rollout/box``: the AV box per
  sim_time of the drive; ``world/av/rollout/hit``: the hit agent's box at the collision;
- ``edits``: one TextLog per edit (level INFO accepted, WARN rejected);
- ``reward/<term>`` and ``reward/total``: Scalars per edit_step; ``risk/n_safe``;
- ``outcome`` (static TextDocument, JSON): collided, at_fault, collided_with, first_collision.

A default blueprint goes with the file: a bird's-eye Spatial2DView of ``world``, a TimeSeriesView
of ``reward`` and ``risk``, and a TextLogView of ``edits``, side by side.

Determinism: the recording id is a UUID5 of the metadata, so two recordings of the same input
hold the same data; rerun stamps every row with a time-based RowId and a chunk id, so the *bytes*
differ between runs; the read-back data (:func:`marl_edit.record.reader.read_rows`, RowIds
dropped) are identical.

Atomicity: the stream writes to ``path + ".part"``; :meth:`EpisodeRecorder.close` flushes,
closes and renames it to the final name (``keep=False`` deletes it instead). If the ``with``
block raises, the ``.part`` file is deleted: there is never a half file under the final name,
and the recorder deletes only the ``.part`` file it created.
"""

from __future__ import annotations

import json
import os
import uuid
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import torch

from marl_edit.edits.base import Op, Reason
from marl_edit.edits.log import EditRecord
from marl_edit.errors import InputError
from marl_edit.geometry.boxes import box_corners
from marl_edit.record import palette as C
from marl_edit.risk.model import RiskResult
from marl_edit.scenario import Scenario
from marl_edit.sim.rollout import Rollout

APPLICATION_ID = "marl-edit"
TIMELINES = ("edit_step", "sim_time")
"""The only timelines a recording holds."""
NAMESPACE = uuid.UUID("6f1c3a52-7d4e-4b8e-9a61-0c2f5b7e9d13")
"""UUID5 namespace of recording ids (the id is derived from the metadata)."""
PART = ".part"
PATH_STRIDE = 5
"""Future paths are drawn through every 5th step (0.5 s at 10 Hz) and the last: a fifth of
the points, the same picture (the boxes per sim_time keep every step)."""
OP_KIND = {int(Op.PERTURB): "perturbed", int(Op.ADD): "added", int(Op.RECONFIGURE): "reconfigured"}


def package_version() -> str:
    """``marl_edit.__version__``, else the installed distribution's version, else ``unknown``."""
    import marl_edit

    v = getattr(marl_edit, "__version__", None)
    if v:
        return str(v)
    try:
        from importlib.metadata import version

        return version("marl-edit")
    except Exception:  # pragma: no cover - not installed
        return "unknown"


def blueprint():
    """The default layout: bird's-eye view | reward & risk time series | edit log."""
    import rerun.blueprint as rrb

    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial2DView(origin="world", name="bird's-eye"),
            rrb.TimeSeriesView(origin="/", contents=["reward/**", "risk/**"], name="reward, risk"),
            rrb.TextLogView(origin="edits", name="edits"),
            column_shares=[3, 2, 2],
        ),
        collapse_panels=True,
    )


def _closed(corners: np.ndarray) -> np.ndarray:
    """[..., 4, 2] box corners -> [..., 5, 2] closed polygon."""
    return np.concatenate([corners, corners[..., :1, :]], -2)


def _boxes(xy: torch.Tensor, yaw: torch.Tensor, size: torch.Tensor) -> np.ndarray:
    """Closed box outlines: xy [..., 2], yaw [...], size (length, width) [2] -> [..., 5, 2]."""
    box = torch.cat([xy.double(), yaw.double()[..., None], size.double().expand(*yaw.shape, 2)], -1)
    return _closed(box_corners(box).numpy())


def edit_line(k: int, record: EditRecord) -> str:
    """The TextLog line of edit ``k``: operation, agent, parameters, accepted / the reason."""
    op = Op(record.op).name if 0 <= record.op < len(Op) else "INVALID"
    params = ", ".join(f"{p:.3g}" for p in record.params)
    verdict = "accepted" if record.accepted else f"rejected ({Reason(record.reason).name})"
    return f"edit {k}: {op} agent {record.agent} params [{params}] -> {verdict}"


class EpisodeRecorder:
    """One episode -> one ``.rrd`` file (module docstring). Also a context manager.

    ``path``: the final file name (its folder is created); ``meta``: str -> str metadata stored
    at ``meta`` (e.g. source, scenario_id, seed, config_hash, planner, episode); ``overwrite``:
    replace an existing file at ``path`` on close (else refused up front).
    """

    def __init__(
        self, path: str | os.PathLike, *, meta: Mapping[str, str], overwrite: bool = False
    ):
        import rerun as rr

        self.path = Path(path)
        self.overwrite = overwrite
        self.part = self.path.with_name(self.path.name + PART)
        if self.path.exists() and not overwrite:
            raise InputError(f"recording {self.path}: the file exists already")
        if self.part.exists():
            raise InputError(f"recording {self.part}: a temporary file of that name exists")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.meta = {str(k): str(v) for k, v in meta.items()}
        self.meta.setdefault("version", package_version())
        doc = json.dumps(self.meta, sort_keys=True)
        self._rec = rr.RecordingStream(
            APPLICATION_ID, recording_id=str(uuid.uuid5(NAMESPACE, doc)), send_properties=False
        )
        self._rec.set_log_time_enabled(False)
        self._rec.set_log_tick_enabled(False)
        self._rec.save(str(self.part), default_blueprint=blueprint())
        self._open = True
        self._step = 0
        self._kind: dict[int, str] = {}
        self._shown: dict[int, np.ndarray] = {}
        """Slot -> the sim_time steps its logged track covers (to clear what an edit removed)."""
        self._logged: dict[int, tuple] = {}
        """Slot -> (colour, tensors) as last logged (:meth:`_unchanged`)."""
        self._anchor_logged: dict[int, tuple | None] = {}
        """Anchor -> colour as last logged (None: cleared)."""
        self._dt = 0.1
        self._t_now = 0
        self._log(
            None,
            None,
            "meta",
            rr.TextDocument(json.dumps(self.meta, indent=1, sort_keys=True)),
            static=True,
        )

    # ------------------------------------------------------------------------- plumbing
    def _at(self, edit_step: int | None, sim_time: float | None) -> None:
        self._rec.reset_time()
        if edit_step is not None:
            self._rec.set_time("edit_step", sequence=int(edit_step))
        if sim_time is not None:
            self._rec.set_time("sim_time", duration=round(float(sim_time), 9))

    def _log(self, edit_step, sim_time, entity: str, archetype, *, static: bool = False) -> None:
        if not self._open:
            raise InputError(f"recording {self.path}: logging after close")
        self._at(edit_step, sim_time)
        self._rec.log(entity, archetype, static=static)

    @staticmethod
    def _one(scenario: Scenario, what: str) -> Scenario:
        if not isinstance(scenario, Scenario) or scenario.batch_size != 1:
            got = scenario.batch_size if isinstance(scenario, Scenario) else type(scenario).__name__
            raise InputError(
                f"EpisodeRecorder.{what}: scenario must be a Scenario with B = 1, got {got}"
            )
        return scenario

    def _now(self, entity: str, outline: np.ndarray | None, color) -> None:
        """The box at t_now on the edit_step alone (None: not on the road then, cleared): what
        the edit_step timeline shows. Rerun sorts a chunk's rows by time, so the per-sim_time
        rows at that edit_step end with the window's last step; this row comes after them."""
        import rerun as rr

        step = self._step
        if outline is None:
            self._log(step, None, entity, rr.Clear(recursive=False))
            return
        strip = rr.LineStrips2D([outline], colors=[C.pack(color)], radii=[C.RADIUS])
        self._log(step, None, entity, strip)

    def _strips(self, entity: str, times: np.ndarray, strips: np.ndarray, color) -> None:
        """One closed strip per sim_time row, on sim_time alone (one columnar send, one chunk).
        A later send of the same entity shadows the earlier one at every time it covers (the
        viewer's latest-at breaks ties by row order): the sim_time view shows the tracks as
        the last edit left them."""
        import rerun as rr

        n = len(times)
        if n == 0:
            return
        self._rec.send_columns(
            entity,
            indexes=[rr.TimeColumn("sim_time", duration=np.round(times, 9))],
            columns=rr.LineStrips2D.columns(
                strips=np.ascontiguousarray(strips, dtype=np.float32),  # rerun's numpy fast path
                colors=np.full(n, C.pack(color), dtype=np.uint32),
            ),  # no per-row radii: the viewer's default line width (8 bytes a row less)
        )

    # ------------------------------------------------------------------------- scene
    def _scene(self, sc: Scenario, risk: RiskResult | None) -> None:
        import rerun as rr

        step, dt, t_now = self._step, float(sc.dt), int(sc.t_now)
        self._dt, self._t_now = dt, t_now
        boxes = [
            _closed(box_corners(b).numpy())
            for b, v in zip(sc.region_box[0].double(), sc.region_valid[0].tolist(), strict=True)
            if v
        ]
        if not self._unchanged(-2, (sc.region_box[0], sc.region_valid[0])):
            self._log(
                step,
                None,
                "world/regions",
                rr.LineStrips2D(boxes, colors=[C.pack(C.REGION)], radii=[C.RADIUS]),
            )
        valid = sc.agent_valid[0]
        T = valid.shape[-1]
        times = np.arange(T) * dt
        outlines = _boxes(
            sc.agent_xy[0], sc.agent_yaw[0], sc.agent_size[0][:, None]
        )  # [N, T, 5, 2]
        for n in range(1, sc.num_agents):
            color = C.KIND_COLORS[self._kind.get(n, "original")]
            key = (color, sc.agent_xy[0, n], sc.agent_yaw[0, n], valid[n], sc.agent_size[0, n])
            if self._unchanged(n, key):  # its sim_time track is the one logged before
                continue
            v = valid[n].numpy()
            entity = f"world/agents/{n}"
            gone = self._shown.get(n, np.zeros_like(v)) & ~v  # steps an edit emptied
            for t in np.flatnonzero(gone):
                self._log(None, times[t], entity, rr.Clear(recursive=False))
            self._strips(entity, times[v], outlines[n][v], color)
            self._shown[n] = v
        self._now(sc, outlines)
        self._paths(sc)
        # the AV: its track on sim_time, its box at t_now per edit_step (green / red)
        ok = risk is None or bool(risk.n_safe[0] > 0)
        color = C.SAFE if ok else C.UNSAFE
        key = (color, sc.agent_xy[0, 0], sc.agent_yaw[0, 0], valid[0], sc.agent_size[0, 0])
        if not self._unchanged(0, key):
            v0 = valid[0].numpy()
            self._strips("world/av", times[v0], outlines[0][v0], color)
        if bool(valid[0, t_now]):
            now = rr.LineStrips2D([outlines[0][t_now]], colors=[C.pack(color)], radii=[C.RADIUS])
        else:
            now = rr.Clear(recursive=False)
        self._log(step, None, "world/av", now)
        if risk is not None:
            self._anchors(risk)

    def _now(self, sc: Scenario, outlines: np.ndarray, hit: int = 0) -> None:
        """``world/now``: every agent's box at t_now on the edit_step alone (what the edit_step
        timeline shows), one strip per agent in its colour (``hit``: that slot magenta and
        thick), ``class_ids`` = the slots. One entity, so one chunk per edit_step: a box per
        agent entity would cost a chunk (~1.2 kB) each."""
        import rerun as rr

        t_now = int(sc.t_now)
        slots = [n for n in range(1, sc.num_agents) if bool(sc.agent_valid[0, n, t_now])]
        colors = [
            C.pack(C.HIT if n == hit else C.KIND_COLORS[self._kind.get(n, "original")])
            for n in slots
        ]
        radii = [C.HIT_RADIUS if n == hit else C.RADIUS for n in slots]
        strips = outlines[slots, t_now] if slots else np.zeros((0, 5, 2))
        self._log(
            self._step,
            None,
            "world/now",
            rr.LineStrips2D(
                strips.astype(np.float32),
                colors=np.array(colors, dtype=np.uint32),
                radii=np.array(radii, dtype=np.float32),
                class_ids=np.array(slots, dtype=np.uint16),
            ),
        )

    def _paths(self, sc: Scenario) -> None:
        """``world/paths``: every agent's future centre path from t_now (every
        :data:`PATH_STRIDE`-th step and the last), one strip per agent in its colour (one
        entity, so one chunk per edit_step; logged when a path changed)."""
        import rerun as rr

        t_now, valid = int(sc.t_now), sc.agent_valid[0]
        kinds = tuple(self._kind.get(n, "original") for n in range(sc.num_agents))
        if self._unchanged(-1, (kinds, sc.agent_xy[0, :, t_now:], valid[:, t_now:])):
            return
        xy = sc.agent_xy[0, :, t_now:].double().numpy()
        ok = valid[:, t_now:].numpy()
        strips, colors = [], []
        for n in range(1, sc.num_agents):
            fut = xy[n][ok[n]]
            if len(fut) > 1:
                strips.append(fut[np.r_[np.arange(0, len(fut) - 1, PATH_STRIDE), len(fut) - 1]])
                colors.append(C.pack(C.KIND_COLORS[kinds[n]]))
        self._log(
            self._step,
            None,
            "world/paths",
            rr.LineStrips2D(strips, colors=np.array(colors, dtype=np.uint32), radii=[C.RADIUS / 2]),
        )

    def _unchanged(self, slot: int, key: tuple) -> bool:
        """Whether ``slot`` was last logged with this (colour, tensors...) ``key``; remembers
        ``key`` otherwise. Unchanged agents are not logged again: the viewer's latest-at query
        shows their earlier edit_step, and the file stays small."""
        last = self._logged.get(slot)
        same = last is not None and all(
            torch.equal(a, b) if isinstance(a, torch.Tensor) else a == b
            for a, b in zip(last, key, strict=True)
        )
        if not same:
            self._logged[slot] = key
        return same

    def _anchors(self, risk: RiskResult) -> None:
        import rerun as rr

        a = risk.anchors
        for m in range(risk.safe.shape[1]):
            entity = f"world/av/anchors/{m}"
            exists = bool(risk.exists[0, m])
            color = (C.SAFE if bool(risk.safe[0, m]) else C.UNSAFE) if exists else None
            if self._anchor_logged.get(m, "unset") == color:  # unchanged since the last edit_step
                continue
            self._anchor_logged[m] = color
            if not exists:
                self._log(self._step, None, entity, rr.Clear(recursive=False))
                continue
            path = a.state[0, m, :, :2].double().numpy()
            self._log(
                self._step,
                None,
                entity,
                rr.LineStrips2D([path], colors=[C.pack(color)], radii=[C.RADIUS / 2]),
            )
        self._log(self._step, None, "risk/n_safe", rr.Scalars(float(risk.n_safe[0])))

    # ------------------------------------------------------------------------- public
    def base(self, scenario: Scenario, *, risk: RiskResult | None = None) -> None:
        """The base scenario (B = 1) on edit_step 0: lanes (static), regions, every agent's
        logged track on sim_time, the AV (and the anchors, green / red, if ``risk`` is given)."""
        import rerun as rr

        sc = self._one(scenario, "base")
        lanes = [
            xy[v].double().numpy()
            for xy, v in zip(sc.lane_xy[0], sc.lane_valid[0], strict=True)
            if int(v.sum()) >= 2
        ]
        self._log(
            None,
            None,
            "world/lanes",
            rr.LineStrips2D(lanes, colors=[C.pack(C.LANE)], radii=[C.RADIUS / 2]),
            static=True,
        )
        self._step = 0
        self._scene(sc, risk)

    def edit(
        self,
        k: int,
        scenario: Scenario,
        record: EditRecord,
        *,
        risk: RiskResult | None = None,
        kind: Mapping[int, str] | None = None,
    ) -> None:
        """The state after edit ``k`` (0-based) on edit_step k + 1: the edit's TextLog line, its
        reward terms (``record.rewards``) and their total, the scene (``scenario``, B = 1) and,
        if given, the anchors of ``risk``. Agent colours follow the accepted edits so far
        (``kind``: slot -> original / perturbed / added / reconfigured overrides them)."""
        import rerun as rr

        sc = self._one(scenario, "edit")
        if record.accepted and record.slot >= 1 and record.op in OP_KIND:
            self._kind[record.slot] = OP_KIND[record.op]
        for slot, name in (kind or {}).items():
            if name not in C.KIND_COLORS:
                raise InputError(
                    f"EpisodeRecorder.edit: kind[{slot}] = {name!r}; expected one of {', '.join(C.KIND_COLORS)}"
                )
            self._kind[int(slot)] = name
        self._step = int(k) + 1
        level = "INFO" if record.accepted else "WARN"
        self._log(self._step, None, "edits", rr.TextLog(edit_line(int(k), record), level=level))
        total = 0.0
        for term, value in sorted(record.rewards.items()):
            self._log(self._step, None, f"reward/{term}", rr.Scalars(float(value)))
            total += float(value)
        self._log(self._step, None, "reward/total", rr.Scalars(total))
        self._scene(sc, risk)

    def drive(self, rollout: Rollout, scenario: Scenario) -> None:
        """The planner's closed-loop drive of ``scenario`` (B = 1) on the last edit_step: the
        driven path, the AV box per sim_time, the hit agent highlighted, and ``outcome``."""
        import rerun as rr

        sc = self._one(scenario, "drive")
        if rollout.ego.shape[0] != 1:
            raise InputError(
                f"EpisodeRecorder.drive: rollout must have B = 1, got {rollout.ego.shape[0]}"
            )
        dt, t_now, step = float(sc.dt), int(sc.t_now), self._step
        ego = rollout.ego[0].double()  # [H + 1, 4]
        self._log(
            step,
            None,
            "world/av/rollout",
            rr.LineStrips2D([ego[:, :2].numpy()], colors=[C.pack(C.DRIVEN)], radii=[C.RADIUS]),
        )
        boxes = _boxes(ego[:, :2], ego[:, 2], sc.agent_size[0, 0])
        times = (t_now + np.arange(len(boxes))) * dt
        self._strips("world/av/rollout/box", times, boxes, C.DRIVEN)
        hit = int(rollout.collided_with[0])
        first = int(rollout.first_collision[0])
        if hit >= 1:
            st = rollout.agent_state[0, hit].double()
            agent = _boxes(st[:, :2], st[:, 2], sc.agent_size[0, hit])
            outlines = _boxes(sc.agent_xy[0], sc.agent_yaw[0], sc.agent_size[0][:, None])
            self._now(sc, outlines, hit=hit)  # the edit_step view: the hit agent stands out
            v = sc.agent_valid[0, hit].numpy()  # and its track on sim_time
            self._strips(f"world/agents/{hit}", np.arange(len(v))[v] * dt, outlines[hit][v], C.HIT)
            at = min(first + 1, len(agent) - 1)
            self._log(
                step,
                (t_now + at) * dt,
                "world/av/rollout/hit",
                rr.LineStrips2D([agent[at]], colors=[C.pack(C.HIT)], radii=[C.HIT_RADIUS]),
            )
        elif hit < 0:
            r = -hit - 1
            poly = _closed(box_corners(sc.region_box[0, r].double()).numpy())
            self._log(
                step,
                None,
                "world/av/rollout/hit",
                rr.LineStrips2D([poly], colors=[C.pack(C.HIT)], radii=[C.HIT_RADIUS]),
            )
        outcome = {
            "collided": bool(rollout.collided[0]),
            "at_fault": bool(rollout.collided_at_fault[0]),
            "collided_with": hit,
            "first_collision": first,
            "offroad": bool(rollout.went_offroad[0]),
        }
        self._log(
            None, None, "outcome", rr.TextDocument(json.dumps(outcome, sort_keys=True)), static=True
        )

    def close(self, *, keep: bool = True, path: str | os.PathLike | None = None) -> Path | None:
        """Flush and close the file; rename the ``.part`` file to ``path`` (default: the name
        given at open) if ``keep``, else delete it. Returns the final path (None if not kept).
        Closing twice is a no-op."""
        if not self._open:
            return None
        self._open = False
        try:
            self._rec.flush()
        finally:
            self._rec.disconnect()
        if not keep:
            self.part.unlink(missing_ok=True)
            return None
        final = Path(path) if path is not None else self.path
        if final != self.path and final.exists() and not self.overwrite:
            self.part.unlink(missing_ok=True)
            raise InputError(f"recording {final}: the file exists already")
        final.parent.mkdir(parents=True, exist_ok=True)
        os.replace(self.part, final)
        self.path = final
        return final

    def __enter__(self) -> EpisodeRecorder:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close(keep=exc_type is None)
