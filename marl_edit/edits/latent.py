"""Latent edit: replace one agent's future by the shipped CVAE's decoding of given standard normals.

The agent keeps its history (steps <= t_now, bit for bit). Its future is decoded in the
context of the scenario with that future removed (the same context Reconfigure samples in):

    z = mu_p(c) + sigma_p(c) eps_z,      d_t = mean_t(z, c) + tau sigma_t(z, c) eps_d,t

(:meth:`~marl_edit.plausibility.cvae.CVAE.prior_params` / :meth:`~...cvae.CVAE.decode`, tau =
``CVAEConfig.sample_noise``) with eps_z [B, Z] and eps_d [B, H, 2] given by the caller (eps_d
None = zeros: the decoder mean, a smooth path), then turned into world states (x, y, yaw, speed)
by :func:`~marl_edit.plausibility.base.displacements_to_states` and written at steps
t_now + 1 .. t_now + min(H, F) (F = T - 1 - t_now; steps past H are left invalid). Under grad
mode the written positions, yaws and speeds are differentiable in eps_z (and eps_d): this is the
latent space a STRIVE-style search optimises (:mod:`marl_edit.search.strive`). Since
z = mu_p + sigma_p eps_z, 0.5 ||eps_z||^2 is the latent's negative log prior density up to a
constant; eps_z = 0 decodes the prior mean.

Checks, first failing reason per row: BAD_NUMBER (a non-finite eps_z or eps_d), BAD_INDEX /
AV_SELECTED / EMPTY_SLOT (:func:`~marl_edit.edits.base.check_pointer`), NOT_VEHICLE, EMPTY_SLOT
where the agent is not valid at t_now, KINEMATIC_LIMIT (:func:`~marl_edit.sim.rules.
kinematic_infeasibility` flags more than ``max_infeasible_share`` of the checked steps of the
agent's new track, history and future together, with ReconfigureConfig's ``limits`` and
``max_infeasible_share``; also where the model returned a non-finite state). A rejected row is
its input row bit for bit.

The edit is not one of the editor's meta-actions (:class:`~marl_edit.edits.base.Op`): it is
logged with the op code :data:`LATENT_OP` and eps_z as the record's parameters (eps_d is not
stored: a logged latent edit uses eps_d = 0), and :func:`marl_edit.edits.log.replay` re-applies
it. Its batch invariance is the environment's: the model runs in float64 and the result is cast
to the scenario's dtype (see :mod:`marl_edit.edits.log`).
"""

from __future__ import annotations

import dataclasses

import torch

from marl_edit.edits import base
from marl_edit.edits.base import EditResult, Reason
from marl_edit.edits.perturb import agent_track
from marl_edit.edits.reconfigure import ReconfigureConfig, default_model, write_track
from marl_edit.plausibility.base import PlausibilityModel, displacements_to_states
from marl_edit.plausibility.cvae import CVAE
from marl_edit.plausibility.features import AgentFeatures
from marl_edit.scenario import AgentType, Scenario
from marl_edit.sim.rules import kinematic_infeasibility

LATENT_OP = 100
"""Op code of a latent edit in an :class:`~marl_edit.edits.log.EditRecord` (log only: not an
:class:`~marl_edit.edits.base.Op`, the editor never chooses it)."""


@dataclasses.dataclass(frozen=True)
class LatentContext:
    """What the decoding of one agent per row needs besides the noise (no gradient). [B] rows."""

    features: AgentFeatures
    """The CVAE's inputs for the agent in the scenario without its future."""
    context: torch.Tensor
    """The context vector c = encoder(features). [B, D]."""
    prior_mu: torch.Tensor
    """mu_p(c). [B, Z]."""
    prior_logstd: torch.Tensor
    """log sigma_p(c). [B, Z]."""


def without_future(scenario: Scenario, idx: torch.Tensor) -> Scenario:
    """``scenario`` with agent ``idx[b]``'s steps after t_now removed (zeroed, invalid); its
    history and every other agent unchanged. idx [B] long (valid slots)."""
    sc = scenario
    B, N, T = sc.agent_valid.shape
    ar = torch.arange(B, device=sc.device)
    slot = torch.arange(N, device=sc.device)[None] == idx[:, None]
    past = torch.arange(T, device=sc.device) <= sc.t_now  # [T]
    track = torch.cat([sc.agent_xy[ar, idx], sc.agent_yaw[ar, idx, :, None]], -1)
    track = torch.cat([track, sc.agent_speed[ar, idx, :, None]], -1)
    track = torch.where(past[None, :, None], track, torch.zeros_like(track))
    return write_track(sc, slot, track, sc.agent_valid[ar, idx] & past[None])


def prepare(scenario: Scenario, agent: torch.Tensor, model: CVAE) -> LatentContext:
    """The CVAE context of agent ``agent[b]`` (valid slots) with its future removed; computed
    without gradient, in the model's dtype. agent [B] long."""
    if not isinstance(model, CVAE):
        raise TypeError(f"the latent edit needs a CVAE, got {type(model).__name__}")
    with torch.no_grad():
        f = model.features(without_future(scenario, agent), agent)
        c = model.encoder(f)
        mu, logstd = model.prior_params(c)
    return LatentContext(f, c, mu, logstd)


def decode_future(
    model: CVAE, ctx: LatentContext, eps_z: torch.Tensor, eps_d: torch.Tensor | None = None
) -> torch.Tensor:
    """The decoded future states (x, y, yaw, speed) in the scenario frame, in the model's dtype,
    differentiable in eps_z / eps_d (module docstring). eps_z [B, Z], eps_d [B, H, 2] or None
    (zeros) -> [B, H, 4] ([m], [rad], [m/s])."""
    dtype = ctx.prior_mu.dtype
    z = ctx.prior_mu + torch.exp(ctx.prior_logstd) * eps_z.to(dtype)
    mean, std = model.decode(z, ctx.context, ctx.features)
    if eps_d is not None and model.config.sample_noise > 0:
        mean = mean + model.config.sample_noise * std * eps_d.to(dtype)
    return displacements_to_states(mean, ctx.features.origin, ctx.features.dt)


def apply(
    scenario: Scenario,
    agent: torch.Tensor,
    eps_z: torch.Tensor,
    eps_d: torch.Tensor | None = None,
    model: PlausibilityModel | None = None,
    cfg: ReconfigureConfig = ReconfigureConfig(),
    *,
    context: LatentContext | None = None,
) -> EditResult:
    """Set agent ``agent[b]``'s future to the decoding of eps_z (module docstring).

    agent [B] long, eps_z [B, Z], eps_d [B, H, 2] or None (zeros); ``model`` the CVAE (the
    shipped one in float64 if None); ``cfg`` supplies the kinematic check (``limits``,
    ``max_infeasible_share``); ``context`` a prebuilt :func:`prepare` of the same scenario and
    agents (the caller vouches for it). Differentiable in eps_z under grad mode.
    """
    sc = scenario
    B, N, T = sc.agent_valid.shape
    t0, dev = sc.t_now, sc.device
    ar = torch.arange(B, device=dev)
    model = model if model is not None else default_model(dev)
    Z, H = model.config.z_dim, model.config.features.horizon
    if eps_z.shape != (B, Z):
        raise ValueError(f"latent.apply: eps_z must be [{B}, {Z}], got {tuple(eps_z.shape)}")
    if eps_d is not None and eps_d.shape != (B, H, 2):
        raise ValueError(f"latent.apply: eps_d must be [{B}, {H}, 2], got {tuple(eps_d.shape)}")

    finite = torch.isfinite(eps_z).all(-1)
    if eps_d is not None:
        finite = finite & torch.isfinite(eps_d).flatten(1).all(-1)
    r_bad = base.code(~finite, Reason.BAD_NUMBER)
    eps_z = torch.where(finite[:, None], eps_z, torch.zeros_like(eps_z))
    if eps_d is not None:
        eps_d = torch.where(finite[:, None, None], eps_d, torch.zeros_like(eps_d))
    r_ptr, idx = base.check_pointer(sc, agent.to(device=dev, dtype=torch.long))
    r_type = base.code(~AgentType.vehicle_mask(sc.agent_type[ar, idx]), Reason.NOT_VEHICLE)
    r_now = base.code(~sc.agent_valid[ar, idx, t0], Reason.EMPTY_SLOT)
    reason = base.first_reason(r_bad, r_ptr, r_type, r_now)
    if not bool((reason == Reason.OK).any()):  # nothing to decode
        return base.result(sc, sc, reason, idx)

    ctx = context if context is not None else prepare(sc, idx, model)
    fut = decode_future(model, ctx, eps_z, eps_d).to(device=dev)  # [B, H, 4]
    bad_fut = ~torch.isfinite(fut).flatten(1).all(-1)  # a diverged model: rejected below
    fut = torch.where(torch.isfinite(fut), fut, torch.zeros_like(fut)).to(sc.dtype)

    # The track: the logged history, then the decoded future (invalid past H).
    F = T - t0 - 1
    n = min(F, H)
    hist = torch.cat([sc.agent_xy[ar, idx, : t0 + 1], sc.agent_yaw[ar, idx, : t0 + 1, None]], -1)
    hist = torch.cat([hist, sc.agent_speed[ar, idx, : t0 + 1, None]], -1)  # [B, t_now + 1, 4]
    pad = torch.zeros(B, F - n, 4, dtype=sc.dtype, device=dev)
    track = torch.cat([hist, fut[:, :n], pad], 1)  # [B, T, 4]
    valid = torch.cat(
        [sc.agent_valid[ar, idx, : t0 + 1], (torch.arange(F, device=dev) < n)[None].expand(B, F)],
        1,
    )
    slot = torch.arange(N, device=dev)[None] == idx[:, None]
    edited = write_track(sc, slot, track, valid)

    with torch.no_grad():
        rule = kinematic_infeasibility(agent_track(edited, idx), cfg.limits)
    flagged = (rule.violated & rule.checked)[:, 0].sum(-1)
    checked = rule.checked[:, 0].sum(-1)
    too_many = (flagged > cfg.max_infeasible_share * checked) | bad_fut
    reason = base.first_reason(reason, base.code(too_many, Reason.KINEMATIC_LIMIT))
    return base.result(sc, edited, reason, idx)
