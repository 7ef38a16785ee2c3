"""Anchor prototypes: fitted on real futures, stored in a versioned file, placed into scenes.

``marl-edit pretrain anchors`` fits them (:func:`fit_prototypes`) on NGSIM train/ windows; the
package ships ``assets/anchors_ngsim_k9.pt``. :func:`place_prototypes` turns them into
:class:`~marl_edit.risk.anchors.Anchors` at each scenario's AV pose.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from marl_edit.files import FileFormatError, atomic_torch_save, check_header, load_torch
from marl_edit.geometry import headings_from_steps, unrotate, wrap_angle
from marl_edit.risk.anchors import Anchors, av_start
from marl_edit.risk.kmeans import KMeansResult, ego_futures, kmeans
from marl_edit.scenario import Scenario

__all__ = [
    "PrototypeFileError",
    "default_prototypes_path",
    "fit_prototypes",
    "load_prototypes",
    "place_prototypes",
    "save_prototypes",
]


def place_prototypes(
    prototypes: torch.Tensor,
    scenario: Scenario,
    names: Sequence[str] | None = None,
) -> Anchors:
    """Ego-frame prototype futures placed at the AV's pose at t_now in every scenario.

    p(k) = p_av + R(yaw_av) p_ego(k) for k = 1..H, p(0) = p_av. Heading: the prototype's yaw
    channel plus yaw_av if it has one, else the direction of the displacement p(k) - p(k-1)
    (kept from the previous step where the displacement is under 1 cm). Speed:
    v(k) = |p(k) - p(k-1)| / dt; step 0 keeps the AV's logged state.

    Shape: prototypes [M, H, 2|3] -> Anchors.state [B, M, H + 1, 4] (all anchors exist).
    """
    sc = scenario
    m, h, d = prototypes.shape
    start = av_start(sc, "place_prototypes")  # [B, 4]
    proto = prototypes.to(device=sc.device, dtype=sc.dtype)
    x0, y0, yaw0 = start[:, 0, None, None], start[:, 1, None, None], start[:, 2, None, None]
    c, s = torch.cos(yaw0), torch.sin(yaw0)
    world = unrotate(proto[None, ..., :2], c, s)  # [B, M, H, 2]
    x = torch.cat([x0.expand(-1, m, 1), x0 + world[..., 0]], -1)  # [B, M, H + 1]
    y = torch.cat([y0.expand(-1, m, 1), y0 + world[..., 1]], -1)
    dx, dy = x[..., 1:] - x[..., :-1], y[..., 1:] - y[..., :-1]
    step = torch.hypot(dx, dy)
    speed = torch.cat([start[:, 3, None, None].expand(-1, m, 1), step / sc.dt], -1)
    if d == 3:
        yaw = wrap_angle(yaw0 + proto[None, ..., 2])
    else:
        d = torch.stack([dx, dy], -1)
        yaw = headings_from_steps(d, yaw0[..., 0].expand(-1, m), sc.dt, 1e-2, step=step)[0]
    yaw = torch.cat([start[:, 2, None, None].expand(-1, m, 1), yaw], -1)
    state = torch.stack([x, y, yaw, speed], -1)
    if names is None:
        names = tuple(f"cluster:{i}" for i in range(m))
    if len(names) != m:
        raise ValueError(f"place_prototypes: {len(names)} names for {m} prototypes")
    exists = torch.ones(sc.batch_size, m, dtype=torch.bool, device=sc.device)
    return Anchors(state=state, exists=exists, names=tuple(names), dt=sc.dt)


PROTOTYPE_FORMAT = "marl-edit-anchor-prototypes"
PROTOTYPE_VERSION = 1


def fit_prototypes(
    windows: Scenario, k: int = 9, *, horizon: int = 50, seed: int = 0, min_speed: float = 1.0
) -> KMeansResult:
    """k-means prototypes of real futures: agent 0 of each window, in its frame at t_now.

    Windows whose agent 0 is slower than ``min_speed`` at t_now are skipped (a parked car's
    future says nothing about how an AV can move). Fit on *train* windows only.
    """
    fut, ok = ego_futures(windows, horizon)
    ok = ok & (windows.agent_speed[:, 0, windows.t_now] >= min_speed)
    return kmeans(fut, k, seed=seed, valid=ok)


class PrototypeFileError(FileFormatError):
    """An anchor prototype file is missing or malformed; the message names the file and field."""


def save_prototypes(path, result: KMeansResult, *, fitted_on: str, seed: int) -> None:
    """Write prototypes as a dict of tensors + strings (loads with ``weights_only=True``),
    atomically (:func:`marl_edit.files.atomic_torch_save`)."""
    order = torch.argsort(result.centers[:, -1, 0])  # slowest (shortest) first
    blob = {
        "format": PROTOTYPE_FORMAT,
        "version": PROTOTYPE_VERSION,
        "fitted_on": fitted_on,
        "seed": seed,
        "centers": result.centers[order].float().contiguous(),
        "counts": result.counts[order].contiguous(),
    }
    atomic_torch_save(blob, path)


def load_prototypes(path) -> torch.Tensor:
    """Prototypes [M, H, D] from :func:`save_prototypes`; :class:`PrototypeFileError` naming the
    file and field."""
    blob = load_torch(path, "anchor prototype", error=PrototypeFileError)
    # files written before the version field existed are version 1 too
    if isinstance(blob, dict) and blob.get("format") == PROTOTYPE_FORMAT:
        blob = {"version": PROTOTYPE_VERSION, **blob}
    check_header(blob, PROTOTYPE_FORMAT, PROTOTYPE_VERSION, path, error=PrototypeFileError)
    centers = blob.get("centers")
    if (
        not isinstance(centers, torch.Tensor)
        or not centers.is_floating_point()
        or centers.dim() != 3
        or centers.shape[-1] not in (2, 3)
        or 0 in centers.shape
    ):
        got = tuple(centers.shape) if isinstance(centers, torch.Tensor) else type(centers).__name__
        raise PrototypeFileError(
            f"{path}: field 'centers' must be a float [M, H, 2|3] tensor, got {got}"
        )
    if not torch.isfinite(centers).all():
        raise PrototypeFileError(f"{path}: field 'centers' holds non-finite values")
    return centers


def default_prototypes_path():
    """The shipped prototypes (k = 9, fitted on NGSIM train/ windows by
    ``marl-edit pretrain anchors``)."""
    from pathlib import Path

    return Path(__file__).resolve().parent.parent / "assets" / "anchors_ngsim_k9.pt"
