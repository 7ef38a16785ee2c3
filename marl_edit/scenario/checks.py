"""Entry checks of a :class:`~marl_edit.scenario.Scenario` for hot paths (the risk and
plausibility judges), with errors that name the argument or field, the index and the value.

:meth:`Scenario.validate` is the thorough check for loaders: it reads one condition at a time, a
host sync each (about 30 per call). A judge called every editing step cannot afford that, so
:func:`check_scenario` splits the work:

1. structure (types, ranks, dtypes, matching sizes, devices, ``dt``, ``t_now``, ``B > 0``):
   plain Python on shapes, no tensor work;
2. values: every condition becomes a bool tensor, all of them stacked and read with **one**
   host sync. Non-finite values are screened by the sums of the float fields (a sum is finite
   only if every term is), the rest are small masked comparisons;
3. only if step 2 flags something are the conditions evaluated again one by one, exactly, to
   build the message. If the only finding is non-finite values under a False mask (allowed:
   masks, not values, say what is missing), those values are replaced by 0 and the cleaned
   scenario is returned, so a judge never lets them reach its arithmetic.

Value conditions (``B`` scenarios, ``N`` agents, ``L`` lanes, ``R`` regions):

- ``agent_xy`` / ``agent_yaw`` / ``agent_speed`` finite where ``agent_valid``;
  ``agent_size`` finite and > 0 for agents valid at some step;
- ``lane_xy`` finite where ``lane_valid``; ``lane_width`` finite and > 0, ``lane_speed_limit``
  finite, for lanes with a valid point; ``lane_half_width`` finite and >= 0 where
  ``lane_valid`` (screened unmasked: padding is 0 from every loader);
- ``region_box`` finite and its length/width > 0 where ``region_valid``;
- ``lane_left`` / ``lane_right`` / ``lane_succ`` in [-1, L); ``agent_type`` a known code;
- on request: the AV (agent 0) valid at ``t_now`` (``av_at_now``), a lane with two valid points
  in every scenario (``need_lanes``), ``agent_index`` (an int, or an integer tensor of one or
  ``B`` entries) in [0, N), and any ``extra`` (flag, message) pairs of the caller.

Not checked here: that each row of ``lane_valid`` is a prefix (valid points first). Reading
every lane mask costs as much as the rest of the check together on real maps (32 lanes x 149
points per scenario); it is a structural property every loader establishes and ``validate``
checks, and editing agents never changes it. A lane counts as valid here iff its first point is.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import torch

from marl_edit.errors import InputError
from marl_edit.scenario.scenario import FIELDS, FLOAT_FIELDS, INDEX_FIELDS, AgentType, Scenario

Detail = Callable[[], str | None]
"""An exact re-check of one condition: the message naming what is wrong, or None if nothing."""


def first_index(bad: torch.Tensor) -> tuple[int, ...]:
    """Index of the first True entry of ``bad`` (which has one)."""
    return tuple(int(i) for i in bad.nonzero()[0].tolist())


def any_last(mask: torch.Tensor) -> torch.Tensor:
    """``mask.any(-1)`` of a bool tensor, as a sum of its uint8 view (about 4x faster on the
    CPU than torch's bool reduction over the last axis). Shape: [..., K] -> [...]."""
    return mask.view(torch.uint8).sum(-1, dtype=torch.int32) > 0


def check_structure(
    sc: Scenario, who: str, error: type[Exception] = InputError, what: str = "scenario"
) -> dict[str, int]:
    """Types, ranks, dtypes, sizes and devices of the fields, ``dt``, ``t_now``, ``scenario_id``.

    No tensor work. Raises ``error`` naming the field. Returns the axis sizes by letter
    (``B``, ``N``, ``T``, ``L``, ``P``, ``S``, ``R``).
    """
    if not isinstance(sc, Scenario):
        raise error(f"{who}: argument '{what}' must be a Scenario, got {type(sc).__name__}")
    dims: dict[str, int] = {"2": 2, "5": 5}
    device = getattr(sc.agent_xy, "device", None)
    for name, (kind, letters) in FIELDS.items():
        v = getattr(sc, name)
        if not isinstance(v, torch.Tensor):
            raise error(f"{who}: field '{name}' must be a torch.Tensor, got {type(v).__name__}")
        if v.dim() != len(letters):
            raise error(
                f"{who}: field '{name}' must have shape [{', '.join(letters)}], got {tuple(v.shape)}"
            )
        if kind == "float":
            ok = v.is_floating_point()
        elif kind == "bool":
            ok = v.dtype == torch.bool
        else:
            ok = v.dtype in (torch.int64, torch.int32)
        if not ok:
            raise error(f"{who}: field '{name}' must be {kind}, got {v.dtype}")
        for axis, letter in enumerate(letters):
            size = v.shape[axis]
            if dims.setdefault(letter, size) != size:
                raise error(
                    f"{who}: field '{name}' axis {axis} ({letter}) has size {size}, expected "
                    f"{dims[letter]} as in the other fields (shape {tuple(v.shape)})"
                )
        if v.device != device:
            raise error(f"{who}: field '{name}' is on {v.device}, agent_xy on {device}")
    if dims["B"] == 0:
        raise error(f"{who}: the {what} batch is empty (B = 0)")
    dt = sc.dt
    if isinstance(dt, bool) or not (isinstance(dt, float | int) and math.isfinite(dt) and dt > 0):
        raise error(f"{who}: field 'dt' must be a positive finite number, got {dt!r}")
    t_now = sc.t_now
    if isinstance(t_now, bool) or not (isinstance(t_now, int) and 0 <= t_now < dims["T"]):
        raise error(f"{who}: field 't_now' must be an int in [0, {dims['T']}), got {t_now!r}")
    if sc.scenario_id and len(sc.scenario_id) != dims["B"]:
        raise error(
            f"{who}: field 'scenario_id' has {len(sc.scenario_id)} entries for {dims['B']} scenarios"
        )
    return dims


def _masks(sc: Scenario) -> dict[str, torch.Tensor]:
    """Where each float field must be finite (the entries its masks call real)."""
    exists = sc.agent_valid.any(-1)
    lane = sc.lane_valid.any(-1)
    return {
        "agent_xy": sc.agent_valid[..., None].expand_as(sc.agent_xy),
        "agent_yaw": sc.agent_valid,
        "agent_speed": sc.agent_valid,
        "agent_size": exists[..., None].expand_as(sc.agent_size),
        "lane_xy": sc.lane_valid[..., None].expand_as(sc.lane_xy),
        "lane_width": lane,
        "lane_half_width": sc.lane_valid[..., None].expand_as(sc.lane_half_width),
        "lane_speed_limit": lane,
        "region_box": sc.region_valid[..., None].expand_as(sc.region_box),
    }


def _fmt(v: torch.Tensor, loc: tuple[int, ...]) -> str:
    x = v[loc].item()
    return repr(x) if isinstance(x, float) else str(x)


Condition = tuple[torch.Tensor, Detail]
"""(flag, detail): the flag (a bool tensor, any shape) is True somewhere if the condition may be
violated; ``detail()`` then decides exactly and names the first violation."""


def where_true(bad: torch.Tensor, describe: Callable[[tuple[int, ...]], str]) -> Condition:
    """A condition whose flag is exact: ``describe(index of the first True entry of bad)``."""

    def detail() -> str | None:
        return describe(first_index(bad)) if bool(bad.any()) else None

    return bad, detail


def _nonfinite_detail(sc: Scenario) -> str | None:
    for name, mask in _masks(sc).items():
        v = getattr(sc, name)
        bad = ~torch.isfinite(v) & mask
        if bool(bad.any()):
            loc = first_index(bad)
            return (
                f"field '{name}' has non-finite value {_fmt(v, loc)} at index {loc}, "
                "an entry marked valid"
            )
    return None


def value_conditions(sc: Scenario, dims: dict[str, int]) -> list[Condition]:
    """The scenario's own value conditions (module docstring), as lazy flags."""
    # Non-finite screen: one sum per float field; the total is finite iff every value is (or a
    # sum of huge finite values overflowed, which the exact detail then clears).
    total = None
    for name in FLOAT_FIELDS:
        s = getattr(sc, name).sum()
        total = s if total is None else total + s
    out: list[Condition] = [(~torch.isfinite(total), lambda: _nonfinite_detail(sc))]

    size, exists = sc.agent_size, any_last(sc.agent_valid)[..., None]
    out.append(
        where_true(
            (size <= 0) & exists,
            lambda loc: f"field 'agent_size' must be > 0, got {_fmt(size, loc)} at index {loc}",
        )
    )
    width = sc.lane_width
    lane_real = sc.lane_valid[..., 0]  # valid points are a prefix (validate's job, see above)
    out.append(
        where_true(
            (width <= 0) & lane_real,
            lambda loc: (
                f"field 'lane_width' must be > 0, got {_fmt(width, loc)} at index {loc} "
                "(a valid lane)"
            ),
        )
    )
    half = sc.lane_half_width
    point_real = sc.lane_valid[..., None].expand_as(half)

    def half_detail() -> str | None:
        bad = (half < 0) & point_real
        if not bool(bad.any()):
            return None
        loc = first_index(bad)
        return (
            f"field 'lane_half_width' must be >= 0, got {_fmt(half, loc)} at index {loc} "
            "(a valid lane point)"
        )

    out.append((half < 0, half_detail))  # unmasked screen; the detail reads the mask
    box = sc.region_box
    out.append(
        where_true(
            (box[..., 3:] <= 0) & sc.region_valid[..., None],
            lambda loc: (
                f"field 'region_box' length/width must be > 0, got "
                f"{_fmt(box, (*loc[:-1], loc[-1] + 3))} at index {(*loc[:-1], loc[-1] + 3)}"
            ),
        )
    )
    n_lanes = dims["L"]
    for name in INDEX_FIELDS:
        v = getattr(sc, name)
        out.append(
            where_true(
                (v < -1) | (v >= n_lanes),
                lambda loc, name=name, v=v: (
                    f"field '{name}' holds lane index {_fmt(v, loc)} at "
                    f"index {loc}, outside [-1, {n_lanes})"
                ),
            )
        )
    types = sc.agent_type
    out.append(
        where_true(
            (types < 0) | (types > int(max(AgentType))),
            lambda loc: f"field 'agent_type' holds unknown code {_fmt(types, loc)} at index {loc}",
        )
    )
    return out


def agent_index_condition(
    agent_index: int | torch.Tensor, dims: dict[str, int], who: str, device
) -> Condition | None:
    """``agent_index`` (an int, or an integer tensor of 1 or B entries) in [0, N).

    Type and shape errors raise at once; a tensor's range becomes a lazy condition (None for an
    int, which is checked here)."""
    b, n = dims["B"], dims["N"]
    if isinstance(agent_index, bool) or not isinstance(agent_index, int | torch.Tensor):
        raise InputError(
            f"{who}: argument 'agent_index' must be an int or an integer tensor, "
            f"got {type(agent_index).__name__}"
        )
    if isinstance(agent_index, int):
        if not 0 <= agent_index < n:
            raise InputError(
                f"{who}: argument 'agent_index' is {agent_index}, outside [0, {n}) "
                f"(the scenario has {n} agents)"
            )
        return None
    idx = agent_index
    if idx.is_floating_point() or idx.is_complex() or idx.dtype == torch.bool:
        raise InputError(
            f"{who}: argument 'agent_index' must be an integer tensor, got {idx.dtype}"
        )
    if idx.numel() != 1 and tuple(idx.shape) != (b,):
        raise InputError(
            f"{who}: argument 'agent_index' must be an int or of shape [{b}], got {tuple(idx.shape)}"
        )
    if idx.device != device:
        raise InputError(
            f"{who}: argument 'agent_index' is on {idx.device}, the scenario on {device}"
        )
    flat = idx.reshape(-1)

    def describe(loc: tuple[int, ...]) -> str:
        at = f" for scenario {loc[0]}" if flat.numel() > 1 else ""
        return (
            f"argument 'agent_index' is {int(flat[loc])}{at}, outside [0, {n}) "
            f"(the scenario has {n} agents)"
        )

    return where_true((flat < 0) | (flat >= n), describe)


NOT_GIVEN = object()
"""Default of :func:`check_scenario`'s ``agent_index``: no agent index to check (None is an
error, not "none given")."""


def zero_masked_nonfinite(sc: Scenario) -> Scenario:
    """The scenario with non-finite float values (all under False masks, checked) set to 0."""
    out = {}
    for name in FLOAT_FIELDS:
        v = getattr(sc, name)
        if not bool(torch.isfinite(v).all()):
            out[name] = torch.nan_to_num(v, nan=0.0, posinf=0.0, neginf=0.0)
    return sc.replace(**out) if out else sc


def check_scenario(
    sc: Scenario,
    who: str,
    *,
    agent_index: int | torch.Tensor | object = NOT_GIVEN,
    av_at_now: bool = False,
    need_lanes: bool = False,
    extra: Sequence[Condition] | Callable[[], Sequence[Condition]] = (),
) -> Scenario:
    """Check a judge's scenario on entry with at most one host sync; see the module docstring.

    ``who`` (``"AnchorRisk"``, ``"CVAE.score"``) starts every message. Raises
    :class:`~marl_edit.errors.InputError` naming the argument or field, index and value.
    ``extra``: the caller's own conditions (of its other arguments), or a function returning
    them, called once the scenario's structure is known to be sound.
    Returns the scenario, or a copy with masked non-finite values zeroed.
    """
    dims = check_structure(sc, who)
    conds = value_conditions(sc, dims)
    if av_at_now:
        if dims["N"] == 0:
            raise InputError(f"{who}: the scenario has no agents (the AV is agent 0)")
        ok = sc.agent_valid[:, 0, sc.t_now]
        conds.append(
            where_true(
                ~ok,
                lambda loc: (
                    f"the AV (agent 0) is not valid at t_now={sc.t_now} in scenario "
                    f"{loc[0]} (field 'agent_valid')"
                ),
            )
        )
    if need_lanes:
        if dims["P"] < 2:
            raise InputError(
                f"{who}: field 'lane_xy' has {dims['P']} points per lane; lanes need 2 or more"
            )
        conds.append(
            where_true(
                ~sc.lane_valid[..., 1].any(-1),
                lambda loc: (
                    f"scenario {loc[0]} has no valid lane (fields 'lane_xy'/'lane_valid': "
                    "no lane with 2 valid points)"
                ),
            )
        )
    if agent_index is not NOT_GIVEN:
        cond = agent_index_condition(agent_index, dims, who, sc.device)
        if cond is not None:
            conds.append(cond)
    conds.extend(extra() if callable(extra) else extra)
    flags = torch.stack([flag.any() for flag, _ in conds])
    if not bool(flags.any()):  # the one host sync of a clean call
        return sc
    for flagged, (_, detail) in zip(flags.tolist(), conds, strict=True):
        msg = detail() if flagged else None
        if msg is not None:
            raise InputError(f"{who}: {msg}")
    return zero_masked_nonfinite(sc)
