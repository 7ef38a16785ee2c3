"""Editor statistics: an editor's mean reward terms, collision rates, n_safe and acceptance over
editing episodes of an env (the learning test and ``tools/editor_study.py`` compare editors
with it on the same seeded episodes)."""

from __future__ import annotations

from marl_edit.search.editors import Editor


def editor_statistics(env, editor: Editor, episodes: int, seed: int = 0) -> dict:
    """Run ``editor`` for ``episodes`` episodes on ``env`` (:func:`~marl_edit.search.episodes.run_episodes`; its config must
    keep the edit logs): the mean of
    every reward term and of the return, the collision and at-fault rates with 95 % Wilson
    intervals, mean n_safe before / after, the solvable share (n_safe after > 0) and the
    acceptance rate per operation (the episodes' edits, from their logs)."""
    from marl_edit.edits.base import Op
    from marl_edit.env.core import TERMS
    from marl_edit.evaluation.stats import Rate, share
    from marl_edit.search.episodes import edit_ops, run_episodes

    sums = dict.fromkeys((*TERMS, "return"), 0.0)
    n = col = fault = solvable = 0
    before = after = 0
    chosen = {o.name.lower(): 0 for o in Op}
    accepted = dict(chosen)
    for ep in run_episodes(env, editor, episodes, seed):
        res, b = ep.result, ep.row
        n += 1
        sums["return"] += ep.ret
        for t in TERMS:
            sums[t] += ep.terms[t]
        col += bool(res.collided[b])
        fault += bool(res.collided_at_fault[b])
        before += int(res.n_safe_base[b])
        after += max(int(res.n_safe[b]), 0)
        solvable += int(res.n_safe[b]) > 0
        for name, ok in edit_ops(ep.log):
            if name in chosen:
                chosen[name] += 1
                accepted[name] += ok
    out = {"episodes": n, **{f"mean_{k}": round(v / n, 6) for k, v in sums.items()}}
    c, f = Rate(col, n), Rate(fault, n)
    edits = [k for k in chosen if k != "terminate"]
    out.update(
        collision_rate=c.rounded(),
        collision_ci95=tuple(c.ci95_rounded()),
        at_fault_rate=f.rounded(),
        at_fault_ci95=tuple(f.ci95_rounded()),
        mean_n_safe_before=share(before, n),
        mean_n_safe_after=share(after, n),
        solvable_share=share(solvable, n),
        acceptance={k: share(accepted[k], chosen[k]) for k in chosen if chosen[k]},
        acceptance_all=round(
            sum(accepted[k] for k in edits) / max(1, sum(chosen[k] for k in edits)), 6
        ),
    )
    return out
