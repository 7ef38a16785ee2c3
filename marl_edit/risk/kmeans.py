"""k-means of real AV futures in the AV's frame at ``t_now`` (the clustered anchors' prototypes).

Seeded k-means++ initialisation, Lloyd iterations; a yaw channel is averaged on the circle.
"""

from __future__ import annotations

import dataclasses

import torch

from marl_edit.geometry import rotate, wrap_angle
from marl_edit.scenario import Scenario

__all__ = ["KMeansResult", "ego_futures", "kmeans"]


def ego_futures(scenario: Scenario, horizon: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The AV's logged future in its own frame at t_now, the input of :func:`kmeans`.

    p_ego(k) = R(-yaw_0) (p(t_now + k) - p(t_now)), yaw_ego(k) = wrap(yaw(t_now + k) - yaw_0),
    k = 1..H. Returns (future [B, H, 3] as (x, y, yaw), valid [B]: every step observed).
    """
    sc = scenario
    t0 = sc.t_now
    if t0 + horizon >= sc.num_steps:
        raise ValueError(
            f"ego_futures: t_now + horizon = {t0 + horizon} is past the last step {sc.num_steps - 1}"
        )
    xy = sc.agent_xy[:, 0, t0 + 1 : t0 + horizon + 1] - sc.agent_xy[:, 0, t0, None]
    yaw0 = sc.agent_yaw[:, 0, t0, None]
    exy = rotate(xy, torch.cos(yaw0), torch.sin(yaw0))
    eyaw = wrap_angle(sc.agent_yaw[:, 0, t0 + 1 : t0 + horizon + 1] - yaw0)
    valid = sc.agent_valid[:, 0, t0 : t0 + horizon + 1].all(-1)
    return torch.cat([exy, eyaw[..., None]], -1), valid


@dataclasses.dataclass(frozen=True)
class KMeansResult:
    """Result of :func:`kmeans` on S samples of shape [H, D]."""

    centers: torch.Tensor
    """Prototype trajectories (cluster means; a yaw channel is a circular mean). Shape: [M, H, D]."""
    labels: torch.Tensor
    """Cluster of each sample. Shape: [S]."""
    inertia: float
    """Sum of squared distances of the samples to their centres (xy channels) [m^2]."""
    counts: torch.Tensor
    """Samples per cluster. Shape: [M]."""


def _kmeans_pp_init(x: torch.Tensor, k: int, generator: torch.Generator) -> torch.Tensor:
    """k-means++ seeding: first centre uniform, then each next one drawn with probability
    proportional to D(x)^2, the squared distance to the nearest chosen centre. x [S, F] -> [k, F]."""
    s = x.shape[0]
    first = torch.randint(s, (1,), generator=generator, device=generator.device).to(x.device)
    centers = [x[first[0]]]
    d2 = ((x - centers[0]) ** 2).sum(-1)
    for _ in range(1, k):
        total = d2.sum()
        if total <= 0:  # fewer distinct points than k: take any point not chosen yet (duplicates)
            probs = torch.ones_like(d2)
        else:
            probs = d2 / total
        nxt = torch.multinomial(probs.to(generator.device), 1, generator=generator).to(x.device)
        centers.append(x[nxt[0]])
        d2 = torch.minimum(d2, ((x - centers[-1]) ** 2).sum(-1))
    return torch.stack(centers)


def kmeans(
    futures: torch.Tensor,
    k: int = 9,
    *,
    generator: torch.Generator | None = None,
    seed: int = 0,
    n_init: int = 4,
    max_iter: int = 100,
    valid: torch.Tensor | None = None,
) -> KMeansResult:
    """Seeded k-means (Lloyd's algorithm, k-means++ seeding) over future trajectories.

    Distance = squared Euclidean over the flattened (x, y) positions of all H steps; a third
    channel (yaw) is not part of the distance, and the prototype yaw is the circular mean of its
    members' yaw. An empty cluster is re-seeded at the sample farthest from its centre. The best
    of ``n_init`` seedings (lowest inertia) is returned. All draws come from ``generator`` (or a
    CPU generator seeded with ``seed``), so the result is reproducible.

    Shape: futures [S, H, D] with D = 2 (x, y) or 3 (x, y, yaw), valid bool [S] or None
    -> centers [k, H, D].
    """
    if futures.dim() != 3 or futures.shape[-1] not in (2, 3):
        raise ValueError(f"kmeans: futures must have shape [S, H, 2|3], got {tuple(futures.shape)}")
    if valid is not None:
        futures = futures[valid.to(torch.bool)]
    s, h, d = futures.shape
    if s < k:
        raise ValueError(f"kmeans: need at least k = {k} samples, got {s}")
    if generator is None:
        generator = torch.Generator().manual_seed(seed)
    x = futures[..., :2].reshape(s, h * 2).to(torch.float64)
    best = None
    for _ in range(max(1, n_init)):
        centers = _kmeans_pp_init(x, k, generator)
        labels = None
        for _ in range(max_iter):
            d2 = torch.cdist(x, centers).pow(2)  # [S, k]
            new = d2.argmin(-1)
            counts = torch.bincount(new, minlength=k)
            for j in (counts == 0).nonzero().flatten().tolist():  # re-seed empty clusters
                far = d2.gather(1, new[:, None])[:, 0].argmax()
                new[far] = j
                d2[far] = 0
                counts = torch.bincount(new, minlength=k)
            sums = torch.zeros_like(centers).index_add_(0, new, x)
            centers = sums / counts[:, None].to(x)
            if labels is not None and torch.equal(new, labels):
                break
            labels = new
        labels = torch.cdist(x, centers).pow(2).argmin(-1)
        inertia = float(((x - centers[labels]) ** 2).sum())
        if best is None or inertia < best[0]:
            best = (inertia, centers, labels)
    inertia, centers, labels = best
    counts = torch.bincount(labels, minlength=k)
    out = centers.reshape(k, h, 2)
    if d == 3:
        yaw = futures[..., 2].to(torch.float64)
        sin = torch.zeros(k, h, dtype=torch.float64, device=x.device).index_add_(
            0, labels, torch.sin(yaw)
        )
        cos = torch.zeros_like(sin).index_add_(0, labels, torch.cos(yaw))
        out = torch.cat([out, torch.atan2(sin, cos)[..., None]], -1)
    return KMeansResult(out.to(futures.dtype), labels, inertia, counts)
