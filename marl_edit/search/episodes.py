"""The editor episode runner: every job and search that runs editing episodes (stress, generate,
the editor as a search method, the editor statistics) runs them here.

A *chunk* is one batched ``EditorVecEnv`` of B rows; :func:`run_chunk` runs exactly one episode
per row and yields each as it finishes (:class:`FinishedEpisode`). A row whose episode is done
waits: it makes refused edits (meta-action -1) until every row has finished, so the episodes
kept are the B first episodes of the B rows, whatever their length (keeping the first episodes
to *finish* of an auto-resetting env would over-represent short ones). A waiting row can end
again only ``max_edits`` steps after its reset, later than every first episode, so no planner
drive is spent beyond the chunk.

Episodes are numbered ``start + (finish order within the chunk)``; a run of many chunks seeds
chunk j by (seed, j) alone (:func:`chunk_seed`), so a chunk's episodes are the same wherever
it runs.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterator

import torch

from marl_edit.search.editors import Editor


@dataclasses.dataclass(frozen=True)
class FinishedEpisode:
    """One finished editing episode of a chunk."""

    index: int
    """Episode number (the chunk's ``start`` + its finish order in the chunk)."""
    row: int
    """The env row b that ran it."""
    k: int
    """Its row in ``result.final_scenario`` and ``result.final_rollout``."""
    result: object
    """The env's :class:`~marl_edit.env.core.StepResult` of the step that finished it."""
    ret: float
    """Its return (sum of the rewards)."""
    terms: dict[str, float]
    """Each reward term summed over the episode (:data:`~marl_edit.env.core.TERMS`)."""

    @property
    def log(self):
        """Its :class:`~marl_edit.edits.log.EditLog`."""
        return self.result.finished_logs[self.row]

    def final(self):
        """Its final scenario (one row, on the CPU)."""
        return self.result.final_scenario.index([self.k]).to("cpu")


def edit_ops(log) -> list[tuple[str, bool]]:
    """(operation name, accepted) of each edit of an episode's log (``invalid`` for a code
    that names no operation)."""
    from marl_edit.edits.base import Op

    return [
        (Op(r.op).name.lower() if 0 <= r.op < len(Op) else "invalid", bool(r.accepted))
        for r in log.records
    ]


def run_chunk(
    env,
    editor: Editor,
    generator: torch.Generator,
    *,
    start: int = 0,
    keep: int | None = None,
    on_step: Callable[[object], None] | None = None,
) -> Iterator[FinishedEpisode]:
    """Run one episode per row of ``env`` (an ``EditorVecEnv`` with ``keep_logs``, reset as the
    caller wants it: its current observation is the first) with ``editor``; yield each as it
    finishes (module docstring). ``keep``: only rows ``< keep`` are yielded (the others run and
    are dropped: a last, partial chunk keeps rows by index, not by episode length).
    ``on_step(result)``: called after every env step, before its episodes are yielded."""
    from marl_edit.env.core import TERMS

    if not env.core.cfg.keep_logs:
        raise ValueError("run_chunk: the env must keep its edit logs (EnvConfig.keep_logs)")
    n = env.num_envs
    keep = n if keep is None else keep
    obs = env.get_observations()
    done = torch.zeros(n, dtype=torch.bool)
    returns = terms = None  # on the env's device: no host copy per step
    got = 0
    while not done.all():
        act = editor(obs, generator).clone()  # a normal tensor (an actor answers in inference mode)
        act[done.to(act.device), 0] = -1.0
        obs, reward, _, _ = env.step(act)
        res = env.last_result
        if returns is None:
            returns = torch.zeros(n, dtype=torch.float64, device=reward.device)
            terms = {t: torch.zeros_like(returns) for t in TERMS}
        returns += reward.double()
        for t in TERMS:
            terms[t] += res.terms[t].double()
        if on_step is not None:
            on_step(res)
        rows = res.finished.tolist()
        for k, b in enumerate(rows):
            if done[b]:  # cannot happen (module docstring); a wrong count is worse than a stop
                raise RuntimeError(f"run_chunk: row {b} ended twice")
            done[b] = True
            if b < keep:
                yield FinishedEpisode(
                    index=start + got,
                    row=b,
                    k=k,
                    result=res,
                    ret=float(returns[b]),
                    terms={t: float(terms[t][b]) for t in TERMS},
                )
                got += 1


def chunk_seed(seed: int, chunk: int) -> int:
    """Seed of chunk ``chunk`` of a run seeded ``seed``: its env draws and editor samples."""
    import numpy as np

    return int(np.random.SeedSequence([seed, chunk]).generate_state(1, np.uint32)[0])


def plan_chunks(episodes: int, size: int) -> list[tuple[int, int, int]]:
    """(chunk, first episode, episodes) of a run: episode i is in chunk i // size."""
    return [(j, s, min(size, episodes - s)) for j, s in enumerate(range(0, episodes, size))]


def run_episodes(env, editor: Editor, episodes: int, seed: int) -> Iterator[FinishedEpisode]:
    """``episodes`` episodes on ``env`` in chunks of its B rows: chunk j reset with
    :func:`chunk_seed` (seed, j) and run by :func:`run_chunk` with a generator of that seed;
    the last chunk keeps its first rows by index."""
    for j, s, n in plan_chunks(episodes, env.num_envs):
        cs = chunk_seed(seed, j)
        env.reset(seed=cs)
        g = torch.Generator().manual_seed(cs)
        yield from run_chunk(env, editor, g, start=s, keep=n)
