"""The plug-in contract: what a user's planner class must (and may) have, and the wrapper that
checks it on every step.

A plug-in (``marl-edit play --planner my_planner.py:MyPlanner``) is a class constructed without
arguments that has

- ``act(obs) -> action`` (required): ``obs`` a :class:`~marl_edit.sim.planner.Observation`
  batched over B scenarios; the action a torch tensor or anything numpy turns into an array
  (an ``np.ndarray``, a list): [B, 2] (acceleration [m/s^2], steering angle [rad]) for
  ``ActionKind.CONTINUOUS``, [B] meta-action indices for ``ActionKind.META``;
- ``reset(scenario, geometry)`` or ``reset(scenario, geometry, mask=None)`` (optional): called
  when scenarios start. A two-argument reset is called for the whole batch even when only the
  rows of ``mask`` restarted (it cannot tell them apart);
- ``action_kind`` (optional): an :class:`~marl_edit.sim.planner.ActionKind` or its value,
  default ``ActionKind.CONTINUOUS``;
- ``time_limit_s`` (optional): the longest one ``act`` or ``reset`` call may take [s], default
  :data:`~marl_edit.planners.containment.DEFAULT_TIME_LIMIT_S` (60 s); ``math.inf``: no limit.
  The environment variable ``MARL_EDIT_PLANNER_TIME_LIMIT`` (seconds) overrides it for every
  job, and ``load(spec, time_limit_s=...)`` and ``CheckedPlanner(..., time_limit_s=...)`` override
  both.

:class:`CheckedPlanner` wraps a plug-in so that its failures never stop a simulation: anything
``act`` (or ``reset``) raises (an exception, ``sys.exit()``, a ``KeyboardInterrupt`` of its own:
:func:`~marl_edit.planners.containment.contain`), an action of the wrong shape, or a non-finite
value marks the rows concerned *invalid* (``invalid`` [B], with a reason per row in
``reasons``) and drives them with a safe action instead (a hard brake, :data:`SAFE_ACCEL` and
zero steering; the meta-action SLOWER for META planners). Invalid drives are counted apart from
collisions. The user's Ctrl-C still stops the job.

A call that runs past the time limit is interrupted and **stops the job**: it raises
:class:`~marl_edit.planners.containment.PlannerTimeoutError` (one line naming the planner, the
limit and ``time_limit_s``; exit code 2 from the CLI), and every later call of the wrapper
raises it again without calling the plug-in. Not "rows invalid and go on", as for a failure,
because a planner that hangs once almost always hangs on every call (an infinite loop, a
deadlock, a wait on something that never comes): going on would cost the limit on every call
(the default stress run makes about 250 batched ``act`` calls, 4 hours at 60 s each; ``play``
one per step of every episode) to yield rows that are all invalid; and the plug-in's state after
an interruption mid-call is unknown, so it is not called again.
"""

from __future__ import annotations

import dataclasses
import inspect
import os

import numpy as np
import torch

from marl_edit.errors import InputError, short_repr
from marl_edit.geometry.lanes import LaneGeometry
from marl_edit.planners.containment import (
    DEFAULT_TIME_LIMIT_S,
    PlannerTimeoutError,
    PluginCall,
    contain,
)
from marl_edit.scenario import Scenario
from marl_edit.sim.controllers import MetaAction
from marl_edit.sim.planner import ActionKind, Observation

SAFE_ACCEL = -5.0  # [m/s^2], highway-env's ContinuousAction lower bound: a hard brake
"""Acceleration of the safe action that replaces an invalid one (steering 0 [rad])."""
SAFE_META = int(MetaAction.SLOWER)
"""Meta-action that replaces an invalid one for ``ActionKind.META`` planners."""


def action_kind_of(planner, spec: str) -> ActionKind:
    """The plug-in's ``action_kind`` (default CONTINUOUS); an unknown one is an InputError."""
    kind = getattr(planner, "action_kind", ActionKind.CONTINUOUS)
    if isinstance(kind, ActionKind):
        return kind
    try:
        return ActionKind(kind)
    except ValueError:
        values = ", ".join(k.value for k in ActionKind)
        raise InputError(
            f"planner {spec!r}: action_kind must be an ActionKind ({values}), got {kind!r}"
        ) from None


def _takes_mask(reset) -> bool:
    """Whether ``reset`` accepts a third positional argument (the restart mask)."""
    try:
        params = list(inspect.signature(reset).parameters.values())
    except (TypeError, ValueError):  # no signature (a builtin): pass the mask
        return True
    if any(p.kind is inspect.Parameter.VAR_POSITIONAL for p in params):
        return True
    positional = (inspect.Parameter.POSITIONAL_ONLY, inspect.Parameter.POSITIONAL_OR_KEYWORD)
    return sum(p.kind in positional for p in params) >= 3


TIME_LIMIT_ENV = "MARL_EDIT_PLANNER_TIME_LIMIT"
"""Environment variable: the time limit per plug-in call [s] for every job (``inf``: none); it
overrides the plug-in's own ``time_limit_s`` and reaches worker processes and Ray tasks."""


def _env_time_limit() -> float | None:
    text = os.environ.get(TIME_LIMIT_ENV, "").strip()
    if not text:
        return None
    try:
        value = float(text)
    except ValueError:
        value = None
    if value is None or not value > 0:  # NaN, 0, negative, not a number
        raise InputError(
            f"{TIME_LIMIT_ENV}: must be a number of seconds > 0 (inf: no limit), got "
            f"{short_repr(text)}"
        )
    return value


def time_limit_of(planner, spec: str, given: float | None = None) -> float:
    """The time limit per ``act`` / ``reset`` call [s]: ``given``, else the environment's
    :data:`TIME_LIMIT_ENV`, else the plug-in's ``time_limit_s``, else
    :data:`DEFAULT_TIME_LIMIT_S`; not a number > 0 is an InputError."""
    if given is None:
        given = _env_time_limit()
    limit = getattr(planner, "time_limit_s", DEFAULT_TIME_LIMIT_S) if given is None else given
    if isinstance(limit, bool) or not isinstance(limit, int | float) or not limit > 0:
        raise InputError(
            f"planner {spec!r}: time_limit_s must be a number of seconds > 0 (inf: no limit), "
            f"got {short_repr(limit)}"
        )
    return float(limit)


PLUGIN_FAILURES = (Exception, SystemExit, GeneratorExit)
"""What turning a plug-in's returned action into a tensor may raise (its ``__array__`` is its
code) and is contained as its failure. Its calls themselves (import, ``__init__``, ``reset``,
``act``) go through :func:`~marl_edit.planners.containment.contain`, which also contains a
``KeyboardInterrupt`` the plug-in raises itself and limits their time."""


def _copied(x):
    """A dataclass of tensors (a Scenario, a LaneGeometry) with every tensor field copied."""
    return dataclasses.replace(
        x,
        **{
            f.name: getattr(x, f.name).clone()
            for f in dataclasses.fields(x)
            if f.init and isinstance(getattr(x, f.name), torch.Tensor)
        },
    )


class CheckedPlanner:
    """A plug-in planner (module docstring) behind the planner protocol, its actions checked.

    ``invalid`` [B] (bool) and ``reasons`` (row -> the first failure's text) say which rows
    failed since the last :meth:`reset` (a reset with a mask clears those rows only). The check
    is batched: one finiteness mask over the batch per step, and Python runs per row only to
    write the reasons of rows that failed.

    ``time_limit_s``: the limit per ``act`` / ``reset`` call [s] (None: the plug-in's own
    ``time_limit_s``, else :data:`DEFAULT_TIME_LIMIT_S`); past it the call raises
    :class:`PlannerTimeoutError` (module docstring).
    """

    def __init__(self, planner, spec: str, time_limit_s: float | None = None):
        act = getattr(planner, "act", None)
        if not callable(act):
            raise InputError(f"planner {spec!r}: {type(planner).__name__} has no callable act(obs)")
        self.planner = planner
        self.spec = spec
        self.action_kind = action_kind_of(planner, spec)
        self.time_limit_s = time_limit_of(planner, spec, time_limit_s)
        """The limit per ``act`` / ``reset`` call [s] (``math.inf``: none)."""
        self.timed_out: str | None = None
        """Set once a call ran past the limit: the error's text, which every later call raises
        again."""
        reset = getattr(planner, "reset", None)
        self._reset = reset if callable(reset) else None
        self._reset_takes_mask = self._reset is not None and _takes_mask(self._reset)
        self.invalid: torch.Tensor | None = None
        """Rows that failed since the last reset. Shape: [B] (bool)."""
        self.reasons: dict[int, str] = {}
        """Row -> why it is invalid (its first failure)."""
        self._scene: tuple | None = None
        """(the simulator's scenario and geometry, the plug-in's copies of them)."""

    def __repr__(self) -> str:
        return f"CheckedPlanner({self.spec!r})"

    # ------------------------------------------------------------------------------ calls
    def _call(self, what: str, fn, *args) -> PluginCall:
        """``fn(*args)`` contained in time (:func:`contain`); a timeout is raised, and kept."""
        if self.timed_out is None:
            call = contain(fn, *args, limit_s=self.time_limit_s)
            if not call.timed_out:
                return call
            self.timed_out = (
                f"planner {self.spec!r}: {what} ran past its time limit of "
                f"{self.time_limit_s:g} s per call (after {call.seconds:.3g} s), so the job stops: "
                f"a planner that hangs once hangs on every call. Set {TIME_LIMIT_ENV}=SECONDS "
                "(or time_limit_s on the planner class; default "
                f"{DEFAULT_TIME_LIMIT_S:g} s, inf: none) if its calls need longer"
            )
        raise PlannerTimeoutError(self.timed_out)

    # ------------------------------------------------------------------------------ flags
    def _flag(self, bad: torch.Tensor, reason: str) -> None:
        """Mark rows ``bad`` [B] invalid with ``reason`` (cold path: only when some failed)."""
        self.invalid = self.invalid | bad  # not in place: the flags may be inference tensors
        for b in bad.nonzero()[:, 0].tolist():
            self.reasons.setdefault(int(b), reason)

    def _ensure(self, B: int, device: torch.device) -> None:
        if self.invalid is None or self.invalid.shape != (B,):
            self.invalid = torch.zeros(B, dtype=torch.bool, device=device)
            self.reasons = {}
        elif self.invalid.device != device:
            self.invalid = self.invalid.to(device)

    # ------------------------------------------------------------------------------ its view
    def _copies(self, scenario: Scenario, geometry: LaneGeometry) -> tuple:
        """The plug-in's own copies of the scene being driven, made once per scene: what it
        writes into them never reaches the simulator, which judges the drive on its own."""
        if self._scene is None or self._scene[0] is not scenario or self._scene[1] is not geometry:
            self._scene = (scenario, geometry, _copied(scenario), _copied(geometry))
        return self._scene[2], self._scene[3]

    def _view(self, obs: Observation) -> Observation:
        """``obs`` with every tensor the plug-in gets its own copy (the per-step state cloned,
        the scene copied once per scene)."""
        scenario, geometry = self._copies(obs.scenario, obs.geometry)
        return dataclasses.replace(
            obs,
            ego=obs.ego.clone(),
            agent_state=obs.agent_state.clone(),
            agent_valid=obs.agent_valid.clone(),
            ego_lane=obs.ego_lane.clone(),
            step=obs.step.clone(),
            lane_coords=None
            if obs.lane_coords is None
            else type(obs.lane_coords)(obs.lane_coords.s.clone(), obs.lane_coords.lat.clone()),
            scenario=scenario,
            geometry=geometry,
        )

    # ------------------------------------------------------------------------------ protocol
    def reset(
        self, scenario: Scenario, geometry: LaneGeometry, mask: torch.Tensor | None = None
    ) -> None:
        B = scenario.batch_size
        device = scenario.agent_xy.device
        if mask is None:
            self.invalid = None
        self._ensure(B, device)
        if mask is not None:
            m = mask.to(device=device, dtype=torch.bool)
            self.invalid = self.invalid & ~m
            for b in m.nonzero()[:, 0].tolist():
                self.reasons.pop(int(b), None)
        if self._reset is None:
            return
        args = self._copies(scenario, geometry)
        if self._reset_takes_mask:
            args = (*args, None if mask is None else mask.clone())
        e = self._call("reset", self._reset, *args).error
        if e is not None:  # a plug-in's failure (sys.exit too) is an invalid drive
            rows = torch.ones(B, dtype=torch.bool, device=device) if mask is None else m
            self._flag(rows, f"the planner's reset raised {type(e).__name__}: {e}")

    def _safe(self, B: int, device, dtype) -> torch.Tensor:
        if self.action_kind is ActionKind.META:
            return torch.full((B,), SAFE_META, dtype=torch.long, device=device)
        out = torch.zeros(B, 2, dtype=dtype, device=device)
        out[:, 0] = SAFE_ACCEL
        return out

    def act(self, obs: Observation) -> torch.Tensor:
        B, device, dtype = obs.ego.shape[0], obs.ego.device, obs.ego.dtype
        self._ensure(B, device)
        all_rows = torch.ones(B, dtype=torch.bool, device=device)
        safe = self._safe(B, device, dtype)
        call = self._call("act", self.planner.act, self._view(obs))
        if call.error is not None:  # a plug-in's failure (sys.exit too) is an invalid drive
            e = call.error
            self._flag(all_rows, f"the planner's act raised {type(e).__name__}: {e}")
            return safe
        raw = call.value
        meta = self.action_kind is ActionKind.META
        try:
            if isinstance(raw, torch.Tensor):
                action = raw.detach()
            else:
                action = torch.as_tensor(np.asarray(raw, dtype=np.float64))
            action = action.to(device=device, dtype=torch.float64 if meta else dtype)
        except PLUGIN_FAILURES as e:
            self._flag(
                all_rows,
                f"the planner's act returned a {type(raw).__name__}, not a tensor or array "
                f"({type(e).__name__}: {e})",
            )
            return safe
        want = (B,) if meta else (B, 2)
        if tuple(action.shape) != want:
            self._flag(
                all_rows,
                f"the planner's act returned shape {tuple(action.shape)}, expected {want}",
            )
            return safe
        finite = torch.isfinite(action) if meta else torch.isfinite(action).all(-1)
        if meta:  # an index of MetaAction: a whole number in range
            finite = (
                finite & (action == action.round()) & (action >= 0) & (action < len(MetaAction))
            )
            action = torch.where(finite, action, float(SAFE_META)).long()
        bad = ~finite
        if bool(bad.any()):  # one host read per step; the rows' texts only when some failed
            what = "an invalid meta-action" if meta else "a non-finite action"
            self._flag(bad, f"the planner's act returned {what}")
            if not meta:
                action = torch.where(bad[:, None], safe, action)
        return action
