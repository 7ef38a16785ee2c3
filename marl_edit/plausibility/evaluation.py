"""Evaluation helpers: trajectory corruptions and the ROC AUC of a plausibility score.

The corruptions replace agent ``a``'s future (steps t_now + 1 .. end) of every scenario of a
batch, in the scenario's own frame, and recompute that future's yaw (path direction) and speed
(|displacement| / dt) the way :meth:`PlausibilityModel.sample` does. Directions are taken in the
agent's frame at t_now (longitudinal = its heading there, lateral = the driver's right).

- :func:`teleport`: from a random step k on, every position is offset by ``distance`` (3 m)
  along a random one of the four directions (+-longitudinal, +-lateral).
- :func:`zigzag`: lateral offset A sin(2 pi f tau), tau = time since now (A = 1 m, f = 1 Hz),
  along the normal of the agent's logged heading at each step.
- :func:`speed_up`: every future displacement scaled by ``factor`` (1.8): p'_t = p_0 + f (p_t - p_0).
- :func:`reverse`: the future mirrored backwards about the agent's lateral axis at now:
  (x, y) -> (-x, y) in the agent frame, i.e. the same path driven in reverse gear.

:func:`roc_auc` is the Mann-Whitney U statistic, AUC = U / (n_pos n_neg) with tied scores
counted one half.
"""

from __future__ import annotations

import math

import torch

from marl_edit.geometry import rotate, unrotate
from marl_edit.plausibility.base import displacements_to_states
from marl_edit.plausibility.features import as_agent_index
from marl_edit.scenario import Scenario


def roc_auc(pos: torch.Tensor, neg: torch.Tensor) -> float:
    """Area under the ROC curve for "pos scores higher than neg" (Mann-Whitney U).

        U = R_pos - n_pos (n_pos + 1) / 2,    AUC = U / (n_pos n_neg)

    R_pos = sum of the ranks (1-based, ties get their average rank) of the pos scores in the
    pooled sample. Equals P(pos > neg) + 1/2 P(pos = neg). pos [n_pos], neg [n_neg] -> float.
    """
    pos = pos.detach().reshape(-1).double().cpu()
    neg = neg.detach().reshape(-1).double().cpu()
    n_pos, n_neg = pos.numel(), neg.numel()
    if n_pos == 0 or n_neg == 0:
        raise ValueError(f"roc_auc needs both classes, got {n_pos} pos and {n_neg} neg")
    x = torch.cat([pos, neg])
    _, inverse, counts = torch.unique(x, sorted=True, return_inverse=True, return_counts=True)
    last_rank = torch.cumsum(counts, 0).double()  # rank of the last member of each tie group
    avg_rank = last_rank - (counts.double() - 1.0) / 2.0
    r_pos = avg_rank[inverse[:n_pos]].sum()
    u = float(r_pos) - n_pos * (n_pos + 1) / 2.0
    return u / (n_pos * n_neg)


def _frame(sc: Scenario, ai: torch.Tensor):
    ar = torch.arange(sc.batch_size, device=sc.device)
    p0 = sc.agent_xy[ar, ai, sc.t_now]
    psi = sc.agent_yaw[ar, ai, sc.t_now]
    return ar, p0, torch.cos(psi), torch.sin(psi)


def with_future(sc: Scenario, agent_index, future_xy: torch.Tensor) -> Scenario:
    """The scenario with agent a's future positions replaced (scenario frame), yaw and speed
    recomputed from the new path; validity unchanged. future_xy [B, T - t_now - 1, 2]."""
    ai = as_agent_index(agent_index, sc.batch_size, sc.device)
    ar, p0, c, s = _frame(sc, ai)
    t0 = sc.t_now
    psi0 = torch.atan2(s, c)
    rel = rotate(future_xy - p0[:, None], c[:, None], s[:, None])
    disp = torch.diff(rel, dim=1, prepend=torch.zeros_like(rel[:, :1]))
    states = displacements_to_states(disp, torch.cat([p0, psi0[:, None]], -1), sc.dt)
    xy, yaw, speed = sc.agent_xy.clone(), sc.agent_yaw.clone(), sc.agent_speed.clone()
    valid = sc.agent_valid[ar, ai, t0 + 1 :]
    xy[ar, ai, t0 + 1 :] = torch.where(valid[..., None], states[..., :2], xy[ar, ai, t0 + 1 :])
    yaw[ar, ai, t0 + 1 :] = torch.where(valid, states[..., 2], yaw[ar, ai, t0 + 1 :])
    speed[ar, ai, t0 + 1 :] = torch.where(valid, states[..., 3], speed[ar, ai, t0 + 1 :])
    return sc.replace(agent_xy=xy, agent_yaw=yaw, agent_speed=speed)


def _future_local(sc: Scenario, ai: torch.Tensor):
    ar, p0, c, s = _frame(sc, ai)
    fut = sc.agent_xy[ar, ai, sc.t_now + 1 :]
    return ar, p0, c, s, rotate(fut - p0[:, None], c[:, None], s[:, None])


def teleport(
    sc: Scenario, agent_index=0, distance: float = 3.0, generator: torch.Generator | None = None
) -> Scenario:
    """A sudden ``distance`` [m] jump from a random future step on (see module docstring)."""
    ai = as_agent_index(agent_index, sc.batch_size, sc.device)
    ar, p0, c, s, loc = _future_local(sc, ai)
    B, F = loc.shape[:2]
    k = torch.randint(0, max(1, F - 1), (B,), generator=generator).to(sc.device)
    d = torch.randint(0, 4, (B,), generator=generator).to(sc.device)
    ang = d.to(sc.dtype) * (math.pi / 2)
    off = distance * torch.stack([torch.cos(ang), torch.sin(ang)], -1)  # [B, 2] agent frame
    after = (torch.arange(F, device=sc.device)[None] >= k[:, None]).to(sc.dtype)
    loc = loc + after[..., None] * off[:, None]
    return with_future(sc, ai, unrotate(loc, c[:, None], s[:, None]) + p0[:, None])


def zigzag(sc: Scenario, agent_index=0, amplitude: float = 1.0, frequency: float = 1.0) -> Scenario:
    """Lateral sine of ``amplitude`` [m] at ``frequency`` [Hz] along the logged heading's normal."""
    ai = as_agent_index(agent_index, sc.batch_size, sc.device)
    ar = torch.arange(sc.batch_size, device=sc.device)
    t0 = sc.t_now
    fut = sc.agent_xy[ar, ai, t0 + 1 :]
    yaw = sc.agent_yaw[ar, ai, t0 + 1 :]
    tau = torch.arange(1, fut.shape[1] + 1, device=sc.device, dtype=sc.dtype) * sc.dt
    lat = amplitude * torch.sin(2 * math.pi * frequency * tau)  # [F]
    normal = torch.stack([-torch.sin(yaw), torch.cos(yaw)], -1)  # driver's right in y-right
    return with_future(sc, ai, fut + lat[None, :, None] * normal)


def speed_up(sc: Scenario, agent_index=0, factor: float = 1.8) -> Scenario:
    """Every future displacement stretched by ``factor``."""
    ai = as_agent_index(agent_index, sc.batch_size, sc.device)
    ar, p0, c, s = _frame(sc, ai)
    fut = sc.agent_xy[ar, ai, sc.t_now + 1 :]
    return with_future(sc, ai, p0[:, None] + factor * (fut - p0[:, None]))


def reverse(sc: Scenario, agent_index=0) -> Scenario:
    """The future mirrored backwards: (x, y) -> (-x, y) in the agent frame at now."""
    ai = as_agent_index(agent_index, sc.batch_size, sc.device)
    ar, p0, c, s, loc = _future_local(sc, ai)
    loc = loc * torch.tensor([-1.0, 1.0], dtype=sc.dtype, device=sc.device)
    return with_future(sc, ai, unrotate(loc, c[:, None], s[:, None]) + p0[:, None])


def max_change(a: Scenario, b: Scenario, agent_index=0) -> torch.Tensor:
    """Largest position change of agent a's valid future between two scenarios [m]. [B]."""
    ai = as_agent_index(agent_index, a.batch_size, a.device)
    ar = torch.arange(a.batch_size, device=a.device)
    t0 = a.t_now
    d = (a.agent_xy[ar, ai, t0 + 1 :] - b.agent_xy[ar, ai, t0 + 1 :]).norm(dim=-1)
    return (d * a.agent_valid[ar, ai, t0 + 1 :]).amax(-1)


CORRUPTIONS = {
    "teleport 3 m": lambda sc, gen: teleport(sc, 0, 3.0, generator=gen),
    "zig-zag 1 m @ 1 Hz": lambda sc, gen: zigzag(sc, 0, 1.0, 1.0),
    "speed x1.8": lambda sc, gen: speed_up(sc, 0, 1.8),
    "reversed": lambda sc, gen: reverse(sc, 0),
}
"""Name -> corruption of agent 0 (the windows' target) used by the AUC tool and tests."""


def scores_in_batches(model, sc: Scenario, agent_index=0, batch: int = 256) -> torch.Tensor:
    """model.score over a large batch, in chunks, without gradients. [B]."""
    out = []
    with torch.no_grad():
        for lo in range(0, sc.batch_size, batch):
            idx = list(range(lo, min(lo + batch, sc.batch_size)))
            ai = agent_index if isinstance(agent_index, int) else agent_index[lo : lo + batch]
            out.append(model.score(sc.index(idx), ai))
    return torch.cat(out)


def corruption_aucs(
    model, windows: Scenario, seed: int = 0, min_change: float = 0.0
) -> dict[str, tuple[float, int]]:
    """AUC of real (negative) vs corrupted (positive) futures of agent 0, per corruption.

    Only windows whose corrupted future moved by at least ``min_change`` [m] somewhere enter
    (both classes, the same windows). Returns name -> (AUC, windows used).
    """
    gen = torch.Generator().manual_seed(seed)
    real = scores_in_batches(model, windows)
    out = {}
    for name, corrupt in CORRUPTIONS.items():
        bad_sc = corrupt(windows, gen)
        keep = max_change(windows, bad_sc) >= min_change
        bad = scores_in_batches(model, bad_sc)
        out[name] = (roc_auc(bad[keep], real[keep]), int(keep.sum()))
    return out
