"""Evaluating editors on the batched env: a trained editor, a uniform-random editor and a
Perturb-only editor (the paper's M0 operation set) on the same seeded episodes.

:func:`evaluate` runs an editor (a function of the ``EditorVecEnv`` observation -> flat actions
[B, 2 + P]) until ``episodes`` episodes have finished and returns, over those episodes: the mean
of every reward term and of the return, the collision and at-fault rates with 95 % Wilson
intervals, mean n_safe before / after, the solvable share, and the acceptance rate per operation.
The env's seed fixes the base scenarios and the edit seeds, so two editors evaluated with the same
config and seed see the same first base scenario in every row.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from marl_edit.metrics import wilson_interval as wilson

Editor = Callable[[object, torch.Generator], torch.Tensor]
"""(observation TensorDict, generator) -> flat actions [B, 2 + P]."""


def random_editor(num_params: int) -> Editor:
    """Uniform over the valid meta-actions and agent slots of each row's mask, parameters
    uniform in [-1, 1]."""

    def act(obs, g: torch.Generator) -> torch.Tensor:
        meta = torch.multinomial(obs["meta_mask"].float(), 1, generator=g)
        agents = obs["agent_mask"].float()
        agents = torch.where(agents.sum(-1, keepdim=True) > 0, agents, 1.0)
        agent = torch.multinomial(agents, 1, generator=g)
        params = torch.rand(meta.shape[0], num_params, generator=g) * 2 - 1
        return torch.cat([meta.float(), agent.float(), params], 1)

    return act


def perturb_only_editor(num_params: int, p_terminate: float = 0.2) -> Editor:
    """The M0 operation set: PerturbAgent on a valid slot (Terminate with ``p_terminate``, or
    when no slot is valid), parameters uniform in [-1, 1]."""
    from marl_edit.edits.base import Op

    def act(obs, g: torch.Generator) -> torch.Tensor:
        agents = obs["agent_mask"].float()
        has = agents.sum(-1) > 0
        stop = (torch.rand(agents.shape[0], generator=g) < p_terminate) | ~has
        meta = torch.where(stop, int(Op.TERMINATE), int(Op.PERTURB)).float()[:, None]
        agents = torch.where(has[:, None], agents, 1.0)
        agent = torch.multinomial(agents, 1, generator=g).float()
        params = torch.rand(agents.shape[0], num_params, generator=g) * 2 - 1
        return torch.cat([meta, agent, params], 1)

    return act


def actor_editor(actor, greedy: bool = False) -> Editor:
    """A trained :class:`~marl_edit.models.EditorActor`: samples (seeded by the generator) or
    its mode."""

    def act(obs, g: torch.Generator) -> torch.Tensor:
        state = torch.get_rng_state()
        torch.manual_seed(int(torch.randint(0, 2**62, (1,), generator=g)))
        try:
            with torch.inference_mode():
                return actor(obs, stochastic_output=not greedy).clone()
        finally:
            torch.set_rng_state(state)

    return act


def evaluate(env, editor: Editor, episodes: int, seed: int = 0) -> dict:
    """Run ``editor`` on ``env`` (an ``EditorVecEnv``, reset with ``seed``) until ``episodes``
    episodes finished; the statistics of the module docstring."""
    from marl_edit.edits.base import Op
    from marl_edit.env.core import TERMS

    g = torch.Generator().manual_seed(seed)
    obs = env.reset(seed=seed)
    B = env.num_envs
    ret = torch.zeros(B, dtype=torch.float64)
    sums = {k: 0.0 for k in (*TERMS, "return")}
    running = {k: torch.zeros(B, dtype=torch.float64) for k in TERMS}
    n = col = fault = solvable = 0
    n_safe_before = n_safe_after = 0.0
    chosen = {o.name.lower(): 0 for o in Op}
    accepted = dict(chosen)
    while n < episodes:
        actions = editor(obs, g)
        obs, reward, _, _ = env.step(actions)
        res = env.last_result
        ret += reward.double()
        for k in TERMS:
            running[k] += res.terms[k].double()
        metas = actions[:, 0].long().tolist()
        for m, ok in zip(metas, res.accepted.tolist(), strict=True):
            if 0 <= m < len(Op):
                chosen[Op(m).name.lower()] += 1
                accepted[Op(m).name.lower()] += bool(ok)
        rows = res.finished[: max(0, episodes - n)]
        for b in rows.tolist():
            n += 1
            sums["return"] += float(ret[b])
            for k in TERMS:
                sums[k] += float(running[k][b])
            col += bool(res.collided[b])
            fault += bool(res.collided_at_fault[b])
            n_safe_before += int(res.n_safe_base[b])
            n_safe_after += max(int(res.n_safe[b]), 0)
            solvable += int(res.n_safe[b]) > 0
        done = res.finished
        ret[done] = 0.0
        for k in TERMS:
            running[k][done] = 0.0
    out = {"episodes": n, **{f"mean_{k}": round(v / n, 6) for k, v in sums.items()}}
    out.update(
        collision_rate=round(col / n, 6),
        collision_ci95=tuple(round(x, 6) for x in wilson(col, n)),
        at_fault_rate=round(fault / n, 6),
        at_fault_ci95=tuple(round(x, 6) for x in wilson(fault, n)),
        mean_n_safe_before=round(n_safe_before / n, 6),
        mean_n_safe_after=round(n_safe_after / n, 6),
        solvable_share=round(solvable / n, 6),
        acceptance={k: round(accepted[k] / chosen[k], 6) for k in chosen if chosen[k]},
        acceptance_all=round(
            sum(accepted[k] for k in chosen if k != "terminate")
            / max(1, sum(chosen[k] for k in chosen if k != "terminate")),
            6,
        ),
    )
    return out
