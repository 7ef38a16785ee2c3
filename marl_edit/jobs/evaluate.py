"""``marl-edit eval``: every scenario-search method on the same bases, planners and budget, and
the paper's tables from those runs.

    marl-edit eval --config configs/eval_paper.yaml [--out DIR]

A *cell* is (scenario set, planner, method, seed). In a cell the method gets the set's ``n_bases``
base scenarios (a held-out pool: highway-env pools generated with ``pool_seed``, real data as
the windows drawn with it), the frozen planner and a budget of ``budget`` planner rollouts per
base scenario, and returns one final scenario per base: its most adversarial find
(:mod:`marl_edit.search.common`). Methods:

- ``editor``: the trained editor (``checkpoint``) samples ``budget`` editing episodes per base
  (one rollout each) and keeps the worst for the planner: an at-fault collision first, else the
  smallest gap to the AV. ``random``: uniform-random edits the same way, in the editor's own env
  config, so over the editor's own operation set (its ``edits.enabled``: the shipped editor's is
  Perturb / AddAgent / Reconfigure / Undrivable / Terminate). ``NAME=CHECKPOINT`` entries of
  ``ablation`` run like ``editor`` with their checkpoint, each in its own env config (M0-M3).
- ``editor-agents`` (a row only where ``agent_editor_checkpoint`` is given): an editor whose env
  config enables agent edits only (Perturb / AddAgent / Reconfigure, and Terminate; no
  Undrivable: M3 of the ablation is one), run like an ablation rung in its own env config.
  ``random-agents``: uniform-random edits with exactly that operation set, in that env config
  (without ``agent_editor_checkpoint``: the editor's env config with Undrivable switched off).
- ``bo``, ``advsim``, ``strive``: :mod:`marl_edit.search.bo`, :mod:`~marl_edit.search.advsim`,
  :mod:`~marl_edit.search.strive` with their default configs, except that STRIVE against the
  ``il`` planner optimises through that planner's own model (``StriveConfig.proxy = "il"``, the
  differentiable proxy) on ``strive_il_proxy_sets``; against ``ppo`` and ``idm``, which have no
  differentiable model here, and elsewhere, through the round's real drive (``proxy = "drive"``);
  and that AdvSim's population is ``min(AdvSimConfig.population, budget // 2)`` (at least 1), so
  that the budget buys at least two generations of its cross-entropy search
  (:func:`~marl_edit.search.advsim.population_for`; the default population 8 at budget 8 would
  be one generation: a single draw of random perturbations, never refitted). Each advsim cell
  records its ``population`` and ``generations``; ``table.md`` says when a cell had fewer than 2
  (a budget of 1).

The ordering checks compare like with like: the full editor against ``random`` (the same
operations), and ``editor-agents`` against ``random-agents``, BO, AdvSim and STRIVE (all of them
edit agents only; none places an Undrivable region).

Every rollout a method spends is counted where it happens (``rollouts`` in the cell), and the
table prints it. What is measured per cell, over its finals:

- the *feasibility filter* (the paper filters physically infeasible scenarios): a final in which
  some agent breaks the kinematic rule (:func:`~marl_edit.sim.rules.kinematic_infeasibility`)
  where its base did not is infeasible; it counts as no collision and is counted apart;
- collision rate and at-fault collision rate (counts ``*_n`` and per base ``*_per_base``, and a
  95 % Wilson interval over the cell's bases), the planner's drive of the final; invalid drives
  (a plug-in failed) count as none and are counted apart;
- what the failures hit: the finals holding an Undrivable region (``region_finals``: share of the
  finals with ``region_valid.any(-1)``; ``region_finals_n``), and the share of the at-fault
  failures (``at_fault_region``) and of all collisions (``collision_region``) whose first hit is
  a region (the drive's ``collided_with < 0``), with their counts (``*_region_n``);
- L2 [m], the plausibility of the edited agents (the paper's L2 to the imitation planner's
  trajectory): for each vehicle a method changed (its future or validity differs from the
  base's; added ones), the mean distance of its track over the IL model's 3 s horizon to the
  plan the shipped IL model makes for it from its past (:func:`edited_agents_l2`), averaged per
  final, then over the finals that changed a vehicle (``l2_il_rows``; the tables state this count,
  summed over a row's cells); ``l2_il_base`` is the same for every vehicle of the unedited bases
  (what logged traffic scores), ``l2_av_il`` the planner's drive against the IL plan for the AV
  (``metrics.l2_to_il``);
- speed / acceleration / jerk JSD [bits] of the finals' other vehicles against the bases' (real
  data for NGSIM sets; highway-env's IDM traffic for its pools), edges fitted on the bases;
- traffic-rule violations: the share of agents breaking at least one rule (``rule_violation_rate``
  ``any``);
- the budget curve: the share of bases with an at-fault collision found within r rollouts.

The tables: per (set, planner) block one row per method. Its at-fault and collision rates are
pooled over the seeds (every seed edits the same bases) with a 95 % Wilson interval *over the
bases*: each base's outcome averaged over the seeds, n = the block's bases (not bases x seeds:
the seeds of one base are not independent draws; the averaged outcomes lie in [0, 1], so this
interval is at least as wide as the binomial one of independent bases). The average over the
blocks pools every base of the row's blocks the same way (n = the bases of all of them). The
other columns are the mean ± sample sd over the seeds, and the average their mean over the
blocks; the region shares of the failures are pooled over the seeds (counts summed), then
averaged over the blocks.

A cell's ``fingerprint`` is the digest of everything its numbers depend on (``depends`` in the
cell): the cell format and metrics version, the package version and a sha256 of the package's
source (every ``marl_edit/**/*.py``, computed once per run) and of its other shipped data
(``marl_edit/assets`` but the planner and editor weights, which count per cell), the device, the
editor checkpoint's env config (every method's pools, traffic and edit rules), the IL model's
file (L2, STRIVE's il proxy), the set's data files (a real-data set), the planner (its
spec and weights: ``ppo`` / ``il`` their shipped files, a plug-in its ``file.py`` or module file),
and the method (an editor's checkpoint bytes and env config, ``random-agents``' env config, a
baseline's config values as this evaluation runs them). A cell of the folder whose fingerprint
differs is *stale*: it is rerun and replaced (``stale_cells`` in ``table.json`` names each and
what changed), never reused. A cell of another evaluation (``n_bases``, ``pool_seed`` or
``budget`` differ, or an older cell format) refuses the folder, nothing overwritten. A
config with more sets, planners or methods reuses the cells of one with fewer: a fingerprint is
of one cell's dependencies, not of the lists.

Output (``out``): ``cells/<set>__<planner>__<method>__s<seed>.json`` (one per cell, written
atomically: a killed evaluation resumes from the cells it finished),
``suites/<cell>/NNNN_<base id>/`` (each collision as ``edit_log.json``, ``final.scn.safetensors``
and ``scenario.json``, replayable by ``marl-edit replay``), ``table.json``, ``table.md``,
``ablation.md`` (with ``ablation``), ``bars.png``, ``histograms.png`` and ``budget.png``.
"""

from __future__ import annotations

import json
import time

from marl_edit.evaluation.comparison import ComparisonConfig as Config
from marl_edit.jobs import checks, outputs

__all__ = ["Config", "report", "run"]
TABLE_FORMAT = "marl-edit eval table"
TABLE_VERSION = 1
"""Of ``table.json`` (its keys before the header are version 1's)."""


# ----------------------------------------------------------------------------- the job
def run(cfg: Config) -> dict:
    """Run (or resume) every cell, then write the tables and plots; returns the table. ``out``
    must be new, empty or a folder of this job (:mod:`marl_edit.jobs.outputs`)."""
    checks.require_device(cfg.device)
    with outputs.claimed("out", cfg.out, "eval", legacy=LEGACY) as claim:
        return _evaluate(cfg, claim.path)


LEGACY = outputs.legacy_holding(
    "cells", ("cells", "suites", "table.json", "table.md", "ablation.md", "*.png")
)
"""An ``out`` of this job from before output manifests (:mod:`marl_edit.jobs.outputs`)."""


def _evaluate(cfg: Config, out) -> dict:
    """:func:`run` in its claimed folder ``out``."""
    from marl_edit.evaluation.cells import run_cells
    from marl_edit.evaluation.tables import evaluation_table
    from marl_edit.files import atomic_text
    from marl_edit.report.eval import markdown, plots

    t0 = time.perf_counter()
    done = run_cells(cfg, out)
    table = {"format": TABLE_FORMAT, "version": TABLE_VERSION}
    table.update(evaluation_table(cfg, done.cells, done.base))
    table.update(
        resumed_cells=done.resumed,
        stale_cells=done.stale,
        seconds=round(time.perf_counter() - t0, 3),
        out=str(out),
    )
    atomic_text(out / "table.json", json.dumps(table, indent=1))
    main = cfg.main_methods
    if main:
        atomic_text(out / "table.md", markdown(table, main))
    if cfg.ablation:
        rungs = cfg.rungs + (("editor",) if "editor" in cfg.methods else ())  # the full one last
        atomic_text(out / "ablation.md", markdown(table["ablation"], rungs, True))
    plots(table if main else table["ablation"], done.cells, out)
    return table


def report(t: dict) -> str:
    """The table as a few lines (``table.md`` holds the tables)."""
    from marl_edit.report.eval import report as text

    return text(t)
