"""Benchmark (issue 27): the simulator step, old code vs new code, in one process.

"Old" is the package at a baseline commit (``--base``, default ``cf69010``): its ``marl_edit/``
is exported with ``git archive`` into a temporary folder as ``marl_edit_base/`` with every
``marl_edit`` name in its sources rewritten (imports, attributes, strings naming one of its
modules: importlib names, planner specs; not file-format tags), so that both packages load side
by side; every ``marl_edit_base.*`` module is checked to come from the copy, every
``marl_edit.*`` one from this tree. "New" is this working tree. Both sides drive the *same*
scenes (built once by the new code, handed to the old code as its own ``Scenario``) with their
own :class:`IDMPlanner`; only public functions are used (``rollout``, ``engine.reset`` /
``observe`` / ``step``, ``IDMPlanner``, ``EditorVecEnv``), so the tool runs before and after the
rewrite. Timings are interleaved repeats (old, new, new, old, ...), median per side, under
``torch.set_num_threads(1)``: the machine's speed variance cancels in the printed ratios. No
absolute timing is a pass/fail.

1. **Operations per step** (torch profiler, ``aten::`` events; B = 64, IDM planner): the count
   of a 20-step rollout minus a 10-step one, over 10 (the reset's cost cancels), per traffic
   mode; and the split of a hand-stepped loop (the same calls as ``rollout``'s) into
   ``engine.step``, ``IDMPlanner.act`` and ``engine.observe`` (whose ``Kinematics`` table is
   lazy: what a planner reads of it counts under ``act``). ``all`` counts every aten event
   (nested ones too, e.g. the ``aten::empty`` inside an ``aten::add``); ``top`` only those
   called from Python (no aten op above them).
2. **Equality**: the old and new rollouts of every timed case agree on the collision flags
   (per step), the first collision step and the party hit, and the AV's final state within
   ``TOL`` (1e-5; the max difference is printed); the compiled side within ``ULPS`` float32
   spacings of the value (fused kernels reorder sums). A mismatch exits 1 at the end.
3. **Rollouts** (``sim.rollout``, 50 steps, 30 agents): B = 64 and 256 x replay, replay-idm, idm
   traffic; old and new seconds per rollout and the new/old speed ratio.
4. **EditorVecEnv** at B = 256 (highway pool, every reward term and the final rollout; random
   masked actions from one seed on both sides): edits/s old and new, ratio, and the max
   difference of the rewards (printed, not part of the exit status).
5. **``marl-edit stress``** with its defaults (``--out`` in a temporary folder): one subprocess
   per side, ``PYTHONPATH`` at the old tree (``marl_edit`` unrenamed) or this one; wall times,
   ratio, and whether the two ``report.json`` agree apart from wall times and keys one side lacks.

**Compiled** (``--compiled``, the default without ``--quick``): a third side, the new code with
``compile="on"`` (:mod:`marl_edit.sim.compiled`; ``MARL_EDIT_COMPILE=on`` for the env and the
stress job): its aten events and compiled-graph calls per step, its rollouts (the first call,
which compiles, timed apart: graphs and seconds), its edits/s and its stress wall time and
report, each against the old code.

    python tools/bench_sim_step.py [--base cf69010] [--quick] [--repeats 5]
                                   [--skip ops,rollout,env,stress] [--no-compiled]

``--quick``: B = 16, ops of 4 - 2 steps, 8-step rollouts, 1 repeat, no env or stress part (what
``tests/test_bench_sim_step.py`` runs with ``--base HEAD``).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import importlib
import io
import json
import os
import re
import shutil
import statistics
import subprocess
import sys
import tarfile
import tempfile
import time
import tokenize
import types
from collections.abc import Callable, Iterator
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]
BASE_PACKAGE = "marl_edit_base"
TOL = 1e-5
"""Largest allowed difference of the AV's final state, old vs new [m, rad, m/s]."""
ULPS = 2
"""Compiled vs old: fused kernels reorder float32 sums, and a position of x metres is held to
a float32 spacing of up to x * 2**-23 (3.05e-5 m between 256 and 512 m): the allowed
difference is max(TOL, ULPS * 2**-23 * the largest |value|)."""
TRAFFIC = ("replay", "replay-idm", "idm")
SPLIT = ("engine.step", "IDMPlanner.act", "engine.observe")
PARTS = ("ops", "rollout", "env", "stress")
COMPILE_VAR = "MARL_EDIT_COMPILE"


# ---------------------------------------------------------------- the old tree, side by side


def export_tree(base: str, dest: Path) -> Path:
    """``git archive`` of ``base``'s ``marl_edit/`` extracted under ``dest``. Returns ``dest``."""
    dest.mkdir(parents=True, exist_ok=True)
    tar = dest / "tree.tar"
    with tar.open("wb") as f:
        subprocess.run(["git", "archive", base, "marl_edit"], cwd=REPO, stdout=f, check=True)
    with tarfile.open(tar) as t:
        t.extractall(dest, filter="data")
    tar.unlink()
    return dest


_IN_STRING = re.compile(r"\bmarl_edit((?:\.\w+)*)")
_STRING_TOKENS = {tokenize.STRING} | {getattr(tokenize, "FSTRING_MIDDLE", tokenize.STRING)}


def _names_module(package: Path, dotted: str) -> bool:
    """``marl_edit<dotted>`` (``dotted`` = ``.a.b`` or empty) is a module or package of the tree
    ``package`` (so ``"marl_edit.jobs.stress"`` is, the file-format tag
    ``"marl_edit.plausibility_model"`` is not)."""
    path = package.joinpath(*[p for p in dotted.split(".") if p])
    return (path / "__init__.py").is_file() or path.with_suffix(".py").is_file()


def rename_source(text: str, package: Path) -> str:
    """``text`` with every ``marl_edit`` name token (imports, ``marl_edit.x`` attributes) and
    every string naming a module of ``package`` (importlib names, ``"marl_edit.x:Class"`` specs,
    ``"marl_edit.planners."`` prefixes) renamed to ``marl_edit_base``; format tags, comments and
    other strings are kept."""
    starts = [0]
    for line in text.splitlines(keepends=True):
        starts.append(starts[-1] + len(line))
    spans = []
    for tok in tokenize.generate_tokens(io.StringIO(text).readline):
        at = starts[tok.start[0] - 1] + tok.start[1]
        if tok.type == tokenize.NAME and tok.string == "marl_edit":
            spans.append(at)
        elif tok.type in _STRING_TOKENS:
            for m in _IN_STRING.finditer(tok.string):
                if _names_module(package, m.group(1)):
                    spans.append(at + m.start())
    for at in sorted(spans, reverse=True):
        text = text[:at] + BASE_PACKAGE + text[at + len("marl_edit") :]
    return text


def renamed_copy(tree: Path, dest: Path) -> Path:
    """Copy ``tree/marl_edit`` to ``dest/marl_edit_base`` with its Python sources renamed
    (:func:`rename_source`). Returns ``dest``."""
    root = dest / BASE_PACKAGE
    shutil.copytree(tree / "marl_edit", root)
    for path in root.rglob("*.py"):
        text = path.read_text()
        new = rename_source(text, tree / "marl_edit")
        if new != text:
            path.write_text(new)
    return dest


def import_base(dest: Path) -> types.ModuleType:
    """Import ``marl_edit_base`` from ``dest`` (first on ``sys.path``)."""
    sys.path.insert(0, str(dest))
    importlib.invalidate_caches()
    return importlib.import_module(BASE_PACKAGE)


def check_origins(base_root: Path) -> tuple[int, int]:
    """Every loaded ``marl_edit_base.*`` module lies under ``base_root``, every ``marl_edit.*``
    one under this repository. Returns (old modules, new modules); raises on a stray one."""
    n_old = n_new = 0
    for name, mod in list(sys.modules.items()):
        top = name.split(".")[0]
        if top not in ("marl_edit", BASE_PACKAGE):
            continue
        file = getattr(mod, "__file__", None)
        if file is None:
            continue
        want = base_root if top == BASE_PACKAGE else REPO / "marl_edit"
        if not Path(file).resolve().is_relative_to(want.resolve()):
            raise RuntimeError(f"{name} was loaded from {file}, not from {want}")
        n_old += top == BASE_PACKAGE
        n_new += top == "marl_edit"
    return n_old, n_new


@dataclasses.dataclass(frozen=True)
class Side:
    """One package's public entry points (old or new)."""

    name: str
    package: str
    root: Path
    compile: str | None = None
    """``sim.rollout``'s ``compile`` (new code only; None: the old code, which has none), and
    ``MARL_EDIT_COMPILE`` while this side's env or stress job runs."""

    def mod(self, sub: str) -> types.ModuleType:
        return importlib.import_module(f"{self.package}.{sub}")

    @property
    def engine(self) -> types.ModuleType:
        return self.mod("sim.engine")

    def rollout(self, *args, **kw):
        if self.compile is not None:
            kw["compile"] = self.compile
        return self.mod("sim.rollout").rollout(*args, **kw)

    @contextlib.contextmanager
    def switched(self) -> Iterator[None]:
        """``MARL_EDIT_COMPILE`` set to this side's ``compile`` (where it has one) meanwhile."""
        if self.compile is None:
            yield
            return
        before = os.environ.get(COMPILE_VAR)
        os.environ[COMPILE_VAR] = self.compile
        try:
            yield
        finally:
            if before is None:
                os.environ.pop(COMPILE_VAR, None)
            else:
                os.environ[COMPILE_VAR] = before

    def stats(self) -> dict:
        """Compile graphs / seconds so far (the compiled side; zeros elsewhere)."""
        if self.compile is None:
            return {"graphs": 0, "seconds": 0.0}
        return self.mod("sim.compiled").STATS.as_dict()

    def planner(self):
        return self.mod("planners").IDMPlanner()

    def scenario(self, sc):
        """``sc`` (a new-code Scenario) as this side's own Scenario type (the same tensors)."""
        cls = self.mod("scenario").Scenario
        if isinstance(sc, cls):
            return sc
        return cls(**{f.name: getattr(sc, f.name) for f in dataclasses.fields(cls)})


def load_sides(base: str, tmp: Path) -> tuple[Side, Side]:
    tree = export_tree(base, tmp / "tree")
    dest = renamed_copy(tree, tmp / "renamed")
    old_pkg = import_base(dest)
    import marl_edit

    old = Side("old", BASE_PACKAGE, Path(old_pkg.__file__).parent)
    new = Side("new", "marl_edit", Path(marl_edit.__file__).parent, compile="off")
    for side in (old, new):  # load what the benchmark uses before checking the origins
        side.mod("sim.rollout"), side.mod("planners"), side.mod("env")
    n_old, n_new = check_origins(old.root)
    print(f"old: {base} -> {old.root / '__init__.py'}  ({n_old} modules, all from the copy)")
    print(f"new: working tree -> {new.root / '__init__.py'}  ({n_new} modules)")
    print(f"     old engine: {old.engine.__file__}\n     new engine: {new.engine.__file__}")
    return old, new


# ---------------------------------------------------------------- scenes


def scenes(batch: int, seed: int):
    """``batch`` highway-env scenes as tools/bench_rollout.py's (8 distinct, repeated; 30 agents,
    50 logged future steps), built by the new code. Shape: [batch, 30, T]."""
    from marl_edit.sources.highway import TrafficConfig, default_cache_dir, generate

    cfg = TrafficConfig(n_agents=30, future_steps=50)
    base = generate("highway", 8, seed, config=cfg, cache_dir=default_cache_dir() / "scenarios")
    return base.index([i % 8 for i in range(batch)])


# ---------------------------------------------------------------- operation counts


def _profiled(fn: Callable[[], object]) -> list[tuple[str, int, int]]:
    """(name, start, end) [ns] of every CPU event the torch profiler records while ``fn`` runs.

    Drives the profiler's own entry points (``torch.autograd._enable_profiler`` /
    ``_disable_profiler``, what ``torch.profiler.profile`` runs) and reads the raw events: the
    public context manager builds its Python event tree on exit, ten times slower than the
    drive itself; it is the fallback where those entry points are missing."""
    try:
        from torch._C._profiler import _ExperimentalConfig
        from torch.autograd import (
            ProfilerActivity,
            ProfilerConfig,
            ProfilerState,
            _disable_profiler,
            _enable_profiler,
            _prepare_profiler,
        )
    except ImportError:
        acts = [torch.profiler.ProfilerActivity.CPU]
        with torch.profiler.profile(activities=acts) as prof:
            fn()
        return [(e.name, e.time_range.start * 1000, e.time_range.end * 1000) for e in prof.events()]
    cfg = ProfilerConfig(
        ProfilerState.KINETO, False, False, False, False, False, _ExperimentalConfig()
    )
    acts = {ProfilerActivity.CPU}
    _prepare_profiler(cfg, acts)
    _enable_profiler(cfg, acts)
    try:
        fn()
    finally:
        result = _disable_profiler()
    return [(e.name(), e.start_ns(), e.start_ns() + e.duration_ns()) for e in result.events()]


def aten_counts(fn: Callable[[], object]) -> dict[str, dict[str, int]]:
    """Run ``fn`` under the torch profiler; its ``aten::`` events per enclosing label (a
    ``record_function`` named in :data:`SPLIT`, else ``other``) and in ``total``, as
    {label: {"all": n, "top": n}} ("top": no aten event encloses it)."""
    events = sorted(_profiled(fn), key=lambda e: (e[1], -e[2]))
    out = {k: {"all": 0, "top": 0} for k in (*SPLIT, "other", "total")}
    stack: list[tuple[str, int, int]] = []  # the enclosing events of the current one
    for ev in events:
        name, t0, t1 = ev
        while stack and not (stack[-1][1] <= t0 and t1 <= stack[-1][2]):
            stack.pop()
        if name.startswith("aten::"):
            label = next((s[0] for s in reversed(stack) if s[0] in SPLIT), "other")
            top = not any(s[0].startswith("aten::") for s in stack)
            for k in (label, "total"):
                out[k]["all"] += 1
                out[k]["top"] += top
        stack.append(ev)
    return out


def labelled_drive(side: Side, sc, steps: int, traffic: str) -> None:
    """The loop of ``sim.rollout`` (reset, then observe / act / step), each call labelled."""
    from torch.autograd.profiler import record_function

    eng, planner = side.engine, side.planner()
    config = eng.SimConfig(action_kind=planner.action_kind)
    with torch.inference_mode():
        state = eng.reset(sc, config, traffic=traffic, horizon=steps)
        planner.reset(state.scenario, state.geometry)
        for _ in range(steps):
            with record_function("engine.observe"):
                obs = eng.observe(state)
            with record_function("IDMPlanner.act"):
                action = planner.act(obs)
            with record_function("engine.step"):
                state, _ = eng.step(state, action)


def ops_per_step(side: Side, sc, traffic: str, short: int, long: int) -> dict:
    """Aten ops per step: rollout(long) minus rollout(short), over (long - short); and the
    split of the labelled loop, the same difference."""
    per = long - short
    r = {
        n: aten_counts(lambda n=n: side.rollout(sc, side.planner(), n, traffic=traffic))
        for n in (short, long)
    }
    d = {n: aten_counts(lambda n=n: labelled_drive(side, sc, n, traffic)) for n in (short, long)}
    res = {k: (r[long]["total"][k] - r[short]["total"][k]) / per for k in ("all", "top")}
    for lab in SPLIT:
        res[lab] = {k: (d[long][lab][k] - d[short][lab][k]) / per for k in ("all", "top")}
    return res


def compiled_ops(side: Side, sc, traffic: str, short: int, long: int) -> dict:
    """The compiled side's events per step, counted as :func:`ops_per_step` counts: ``aten::``
    events (all / top) and calls of compiled graphs."""
    per = long - short
    counts = {}
    for n in (short, long):
        run = lambda n=n: side.rollout(sc, side.planner(), n, traffic=traffic)  # noqa: E731
        run()  # compiled (once per traffic mode) before counting
        events = _profiled(run)
        counts[n] = {
            "all": sum(e[0].startswith("aten::") for e in events),
            "graphs": sum(e[0].startswith("Torch-Compiled Region") for e in events),
        }
    res = {k: (counts[long][k] - counts[short][k]) / per for k in ("all", "graphs")}
    res["top"] = res["all"]
    return res


def run_ops(
    old: Side, new: Side, batch: int, seed: int, short: int, long: int, comp: Side | None
) -> dict:
    sc = scenes(batch, seed)
    print(
        f"\n== aten operations per simulator step, B = {batch}, IDM planner "
        f"(rollout({long}) - rollout({short})) / {long - short}"
    )
    print(
        f"{'traffic':<11} {'count':<4} {'old':>8} {'new':>8} {'new/old':>8}   split new "
        f"({' / '.join(SPLIT)})"
    )
    table = {}
    for traffic in TRAFFIC:
        o = ops_per_step(old, old.scenario(sc), traffic, short, long)
        n = ops_per_step(new, sc, traffic, short, long)
        table[traffic] = {"old": o, "new": n}
        for k in ("all", "top"):
            split = " / ".join(f"{n[lab][k]:.0f}" for lab in SPLIT)
            split_old = " / ".join(f"{o[lab][k]:.0f}" for lab in SPLIT)
            print(
                f"{traffic:<11} {k:<4} {o[k]:8.1f} {n[k]:8.1f} {n[k] / max(o[k], 1e-9):8.3f}"
                f"   {split}   (old {split_old})"
            )
        if comp is not None:
            c = table[traffic]["compiled"] = compiled_ops(comp, sc, traffic, short, long)
            print(
                f"{traffic:<11} {'compiled':<8} aten {c['all']:6.1f} per step "
                f"({c['all'] / max(o['all'], 1e-9):.4f} of old), compiled-graph calls "
                f"{c['graphs']:.1f} per step"
            )
    return table


# ---------------------------------------------------------------- equality


@dataclasses.dataclass
class Agreement:
    same_flags: bool
    max_diff: float
    tol: float = TOL

    @property
    def ok(self) -> bool:
        return self.same_flags and self.max_diff <= self.tol


def compare(a, b, ulps: int = 0) -> Agreement:
    """Old vs new rollout: collision flags, first collision, party hit; final AV state."""
    same = (
        torch.equal(a.collision, b.collision)
        and torch.equal(a.first_collision, b.first_collision)
        and torch.equal(a.collided_with, b.collided_with)
    )
    diff = (a.ego[:, -1].double() - b.ego[:, -1].double()).abs().max().item()
    scale = a.ego[:, -1].abs().max().item()
    return Agreement(same, diff, max(TOL, ulps * 2.0**-23 * scale))


# ---------------------------------------------------------------- timing


def interleaved(runs: dict[str, Callable[[], object]], repeats: int) -> tuple[dict, dict]:
    """Each callable once to warm up, then ``repeats`` rounds in alternating order.
    Returns ({name: median seconds}, {name: last result})."""
    last = {k: f() for k, f in runs.items()}
    times: dict[str, list[float]] = {k: [] for k in runs}
    names = list(runs)
    for r in range(repeats):
        for k in names if r % 2 == 0 else names[::-1]:
            t0 = time.perf_counter()
            last[k] = runs[k]()
            times[k].append(time.perf_counter() - t0)
    return {k: statistics.median(v) for k, v in times.items()}, last


def run_rollouts(
    old: Side, new: Side, batches, steps: int, repeats: int, seed: int, comp: Side | None
) -> list:
    print(
        f"\n== sim.rollout, IDM planner, {steps} steps, 30 agents "
        f"({repeats} interleaved repeats, median)"
        + (f"; 'compiled' = the new code with compile='on' ({COMPILE_VAR})" if comp else "")
    )
    print(
        f"{'B':>4} {'traffic':<11} {'old [s]':>9} {'new [s]':>9} {'new/old speed':>14}  "
        f"{'same':>5} {'max |d final AV|':>17}"
        + (
            f" {'compiled [s]':>12} {'comp/old speed':>15} {'same':>5} {'max |d|':>9}"
            if comp
            else ""
        )
    )
    rows = []
    for batch in batches:
        sc = scenes(batch, seed)
        sc_old = old.scenario(sc)
        for traffic in TRAFFIC:
            runs = {
                "old": lambda s=sc_old, tr=traffic: old.rollout(
                    s, old.planner(), steps, traffic=tr
                ),
                "new": lambda s=sc, tr=traffic: new.rollout(s, new.planner(), steps, traffic=tr),
            }
            extra = ""
            if comp is not None:
                runs["compiled"] = lambda s=sc, tr=traffic: comp.rollout(
                    s, comp.planner(), steps, traffic=tr
                )
                before, t0 = comp.stats(), time.perf_counter()
                runs["compiled"]()  # the compile, timed apart from the runs
                first, after = time.perf_counter() - t0, comp.stats()
                made = after["graphs"] - before["graphs"]
                print(
                    f"     compiled {traffic}: first call {first:.1f} s "
                    f"({made} graph(s) compiled in {after['seconds'] - before['seconds']:.1f} s)"
                )
            t, last = interleaved(runs, repeats)
            agree = compare(last["old"], last["new"])
            agree_c = compare(last["old"], last["compiled"], ULPS) if comp is not None else None
            rows.append((batch, traffic, t["old"], t["new"], agree, t.get("compiled"), agree_c))
            if comp is not None:
                extra = (
                    f" {t['compiled']:12.4f} {t['old'] / t['compiled']:14.2f}x "
                    f"{str(agree_c.same_flags):>5} {agree_c.max_diff:9.2e}"
                )
            print(
                f"{batch:4d} {traffic:<11} {t['old']:9.4f} {t['new']:9.4f} "
                f"{t['old'] / t['new']:13.2f}x  {str(agree.same_flags):>5} "
                f"{agree.max_diff:17.2e}{extra}"
            )
    return rows


def random_actions(obs, generator: torch.Generator, n_params: int) -> torch.Tensor:
    """Flat actions [B, 2 + P] as tools/bench_editor_env.py: masked-uniform meta and agent,
    parameters uniform in [-1, 1]."""
    meta_mask, agent_mask = obs["meta_mask"].float(), obs["agent_mask"].float()
    agent_mask = torch.where(agent_mask.sum(-1, keepdim=True) > 0, agent_mask, 1.0)
    meta = torch.multinomial(meta_mask, 1, generator=generator).float()
    agent = torch.multinomial(agent_mask, 1, generator=generator).float()
    params = torch.rand(meta.shape[0], n_params, generator=generator) * 2 - 1
    return torch.cat([meta, agent, params], 1)


class EnvRunner:
    """One side's EditorVecEnv stepped in blocks of ``steps`` random-action calls."""

    def __init__(self, side: Side, batch: int, seed: int):
        self.side = side
        env_mod = side.mod("env")
        cfg = env_mod.EnvConfig(pool="highway", pool_size=64, num_envs=batch, seed=seed)
        self.env = env_mod.EditorVecEnv(cfg, side.planner())
        self.n_params = side.mod("edits.action").NUM_PARAMS
        self.gen = torch.Generator().manual_seed(seed)
        self.obs = self.env.reset(seed=seed)
        self.rewards: list[torch.Tensor] = []

    def block(self, steps: int) -> None:
        with self.side.switched():
            self._block(steps)

    def _block(self, steps: int) -> None:
        for _ in range(steps):
            self.obs, reward, _, _ = self.env.step(
                random_actions(self.obs, self.gen, self.n_params)
            )
            self.rewards.append(reward.clone())


def run_env(
    old: Side, new: Side, batch: int, steps: int, repeats: int, seed: int, comp: Side | None
) -> dict:
    print(
        f"\n== EditorVecEnv, B = {batch}, highway pool, all reward terms + final rollout, "
        f"blocks of {steps} steps ({repeats} interleaved repeats, median)"
    )
    sides = (old, new) if comp is None else (old, new, comp)
    envs = {s.name: EnvRunner(s, batch, seed) for s in sides}
    if comp is not None:
        t0 = time.perf_counter()
        envs["compiled"].block(steps)  # compiles its graphs
        print(f"     compiled env: first block {time.perf_counter() - t0:.1f} s, {comp.stats()}")
        envs["compiled"].rewards.clear()
        envs["compiled"] = EnvRunner(comp, batch, seed)  # the same draws as the others
    t, _ = interleaved({k: lambda e=e: e.block(steps) for k, e in envs.items()}, repeats)
    edits = {k: batch * steps / v for k, v in t.items()}
    ro = torch.stack(envs["old"].rewards)
    diffs = {}
    for k in envs:
        r = torch.stack(envs[k].rewards)
        diffs[k] = (
            (ro.double() - r.double()).abs().max().item() if ro.shape == r.shape else float("inf")
        )
    line = (
        f"edits/s old {edits['old']:9.1f}   new {edits['new']:9.1f}   "
        f"new/old {edits['new'] / edits['old']:6.2f}x   max |d reward| {diffs['new']:.2e}"
    )
    if comp is not None:
        line += (
            f"   compiled {edits['compiled']:9.1f}   compiled/old "
            f"{edits['compiled'] / edits['old']:6.2f}x   max |d reward| {diffs['compiled']:.2e}"
        )
    print(line + f" over {ro.shape[0]} steps")
    return {"edits_per_s": edits, "max_reward_diff": diffs}


WALL_KEYS = ("seconds", "wall", "time", "elapsed")


def _strip(x, paths: dict[str, str]):
    """A report without its wall-time fields (keys naming seconds / wall / time), with the
    folders of ``paths`` (e.g. the run's output folder) replaced by their placeholder."""
    if isinstance(x, dict):
        return {k: _strip(v, paths) for k, v in x.items() if not any(w in k for w in WALL_KEYS)}
    if isinstance(x, list):
        return [_strip(v, paths) for v in x]
    if isinstance(x, str):
        for path, name in paths.items():
            x = x.replace(path, name)
    return x


def _differing(a, b, path: str = "") -> Iterator[str]:
    """Paths where two JSON values differ (keys on one side only are skipped; list items as
    ``[*]``)."""
    if isinstance(a, dict) and isinstance(b, dict):
        for k in a.keys() & b.keys():
            yield from _differing(a[k], b[k], f"{path}.{k}")
    elif isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        for x, y in zip(a, b, strict=True):
            yield from _differing(x, y, f"{path}[*]")
    elif a != b:
        yield path or "."


def _one_side(a, b, path: str = "") -> Iterator[str]:
    """Paths of keys that only one of two JSON values has."""
    if isinstance(a, dict) and isinstance(b, dict):
        for k in a.keys() ^ b.keys():
            yield f"{path}.{k}"
        for k in a.keys() & b.keys():
            yield from _one_side(a[k], b[k], f"{path}.{k}")
    elif isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        for x, y in zip(a, b, strict=True):
            yield from _one_side(x, y, f"{path}[*]")


def run_stress(old_tree: Path, tmp: Path, repeats: int, extra: list[str], compiled: bool) -> dict:
    print(
        f"\n== marl-edit stress (defaults{' ' + ' '.join(extra) if extra else ''}), "
        f"one subprocess per side, {repeats} interleaved repeat(s)"
    )
    paths = {"old": old_tree, "new": REPO}
    switch = {"old": {}, "new": {COMPILE_VAR: "off"}}
    if compiled:
        paths["compiled"], switch["compiled"] = REPO, {COMPILE_VAR: "on"}
    for k, p in paths.items():
        got = subprocess.run(
            [sys.executable, "-c", "import marl_edit; print(marl_edit.__file__)"],
            env={**os.environ, "PYTHONPATH": str(p)},
            cwd=tmp,
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
        if not Path(got).resolve().is_relative_to(p.resolve()):
            raise RuntimeError(f"stress {k}: marl_edit imported from {got}, not {p}")
        print(f"{k}: PYTHONPATH={p} -> {got}")
    times: dict[str, list[float]] = {k: [] for k in paths}
    reports = {}
    for r in range(repeats):
        for k in list(paths) if r % 2 == 0 else list(paths)[::-1]:
            out = tmp / f"stress-{k}-{r}"
            cmd = [sys.executable, "-m", "marl_edit.cli", "stress", "--out", str(out), *extra]
            t0 = time.perf_counter()
            proc = subprocess.run(
                cmd,
                env={**os.environ, "PYTHONPATH": str(paths[k]), **switch[k]},
                cwd=tmp,
                capture_output=True,
                text=True,
            )
            times[k].append(time.perf_counter() - t0)
            if proc.returncode != 0:
                raise RuntimeError(f"stress {k} exited {proc.returncode}:\n{proc.stderr[-2000:]}")
            paths_of = {str(out.resolve()): "<out>", str(out): "<out>", str(paths[k]): "<root>"}
            reports[k] = _strip(json.loads((out / "report.json").read_text()), paths_of)
    t = {k: statistics.median(v) for k, v in times.items()}
    out = {"seconds": t}
    for k in paths:
        if k == "old":
            continue
        a, b = reports["old"], reports[k]
        diff = sorted(set(_differing(a, b)))
        only = sorted(set(_one_side(a, b)))
        print(
            f"wall old {t['old']:.1f} s   {k} {t[k]:.1f} s   {k}/old speed {t['old'] / t[k]:.2f}x"
        )
        print(
            f"{k} vs old report apart from wall times: "
            f"{'same' if not diff else 'DIFFER at ' + ', '.join(diff)}"
            f"{'; keys on one side only: ' + ', '.join(only) if only else ''}"
        )
        out[k] = {"differ": diff, "one_side": only}
    return out


# ---------------------------------------------------------------- main


@contextlib.contextmanager
def workdir(keep: str | None) -> Iterator[Path]:
    if keep:
        p = Path(keep)
        p.mkdir(parents=True, exist_ok=False)
        yield p
    else:
        with tempfile.TemporaryDirectory(prefix="bench_sim_step-") as d:
            yield Path(d)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", default="cf69010", help="baseline commit (the old code)")
    ap.add_argument("--quick", action="store_true", help="B = 16, few steps, ops + rollouts")
    ap.add_argument("--repeats", type=int, default=5, help="interleaved timing repeats")
    ap.add_argument("--env-steps", type=int, default=10, help="VecEnv.step calls per block")
    ap.add_argument("--stress-repeats", type=int, default=1)
    ap.add_argument("--stress-args", default="", help="extra stress flags (quoted)")
    ap.add_argument("--skip", default="", help=f"comma list of parts to skip: {','.join(PARTS)}")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--keep", default=None, help="work in this new folder and keep it")
    ap.add_argument("--json", default=None, help="write the numbers to this file")
    ap.add_argument(
        "--compiled",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="also time the new code compiled (sim.compiled; default: on, off with --quick)",
    )
    args = ap.parse_args(argv)
    skip = {s for s in args.skip.split(",") if s}
    if skip - set(PARTS):
        ap.error(f"--skip: unknown part(s) {', '.join(sorted(skip - set(PARTS)))}")
    if args.quick:
        skip |= {"env", "stress"}
        ops_b, roll_b, short, long, steps, repeats = 16, (16,), 2, 4, 8, 1
    else:
        ops_b, roll_b, short, long, steps, repeats = 64, (64, 256), 10, 20, 50, args.repeats
    torch.set_num_threads(1)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} thread, base {args.base}")
    result: dict = {"base": args.base}
    with workdir(args.keep) as tmp:
        old, new = load_sides(args.base, tmp)
        use_compiled = args.compiled if args.compiled is not None else not args.quick
        comp = dataclasses.replace(new, name="compiled", compile="on") if use_compiled else None
        if "ops" not in skip:
            result["ops"] = run_ops(old, new, ops_b, args.seed, short, long, comp)
        ok = True
        if "rollout" not in skip:
            rows = run_rollouts(old, new, roll_b, steps, repeats, args.seed, comp)
            ok = all(r[4].ok and (r[6] is None or r[6].ok) for r in rows)
            result["rollout"] = [
                {
                    "batch": b,
                    "traffic": tr,
                    "old_s": o,
                    "new_s": n,
                    "same_flags": a.same_flags,
                    "max_diff": a.max_diff,
                    "compiled_s": c,
                    "compiled_same_flags": None if ac is None else ac.same_flags,
                    "compiled_max_diff": None if ac is None else ac.max_diff,
                }
                for b, tr, o, n, a, c, ac in rows
            ]
            for k, i in (("new", 4), ("compiled", 6)):
                agree = [r[i] for r in rows if r[i] is not None]
                if not agree:
                    continue
                worst = max(a.max_diff for a in agree)
                print(
                    f"equality old vs {k}: {'OK' if all(a.ok for a in agree) else 'MISMATCH'} "
                    f"(flags {'same' if all(a.same_flags for a in agree) else 'differ'}, max |d "
                    f"final AV state| {worst:.2e}, tolerance "
                    f"{max(a.tol for a in agree):.2g})"
                )
            if comp is not None:
                result["compile"] = comp.stats()
        if "env" not in skip:
            result["env"] = run_env(old, new, 256, args.env_steps, repeats, args.seed, comp)
        if "stress" not in skip:
            extra = args.stress_args.split()
            result["stress"] = run_stress(
                tmp / "tree", tmp, args.stress_repeats, extra, comp is not None
            )
    result["ok"] = ok
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=1, default=str))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
