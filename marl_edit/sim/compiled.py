"""The compiled closed loop: one ``torch.compile`` graph per simulator step.

A closed-loop step (``observe``, the planner's ``act``, ``step``) is a few thousand tiny tensor
operations in eager PyTorch; compiled by inductor it is one graph of fused kernels. Two kinds:

- **closed loop** (a *compilable* planner, :class:`CompilablePlanner`: the built-in
  :class:`~marl_edit.planners.idm.IDMPlanner`): ``observe``, ``act`` and ``step`` in one graph;
  the planner's per-step state goes in and out as tensors (``act_state`` / ``act_with`` /
  ``set_act_state``), so it is a function of its inputs.
- **step only** (any other planner, user plug-ins included): the planner runs eager, as it
  always did (its containment, timers and checks untouched), and ``engine.step`` is compiled.

Shapes are dynamic (``dynamic=True``): one graph serves every batch size, agent, lane and
region count of a traffic mode and action kind; the editor env's final rollout, whose batch is
the number of episodes that just ended, does not recompile. The host values a step reads
(``any_reactive``, ``any_log_idm``, ``any_open_end``, the geometry's ``uniform``) are fixed at
reset and select the graph; ``common_step`` is dropped (``None``) on the compiled path, so the
periodic decisions are masks on the step counter inside the graph rather than host branches
(the same results: an aligned batch decides on the same steps either way). Tensors are made
contiguous once per drive (:func:`prepare`) so that strides never trigger a recompile.

Compiled and eager steps agree within float32 rounding (fused kernels reorder a few sums: at
most one or two float32 spacings of a position, 3.05e-5 m at 256-512 m, over the golden
rollouts compared; a neural planner amplifies it); collision and off-road flags, the first
collision step and the party hit are the same in every case compared.

The switch: :func:`resolve` reads ``SimConfig.compile`` (``"auto"``, ``"on"``, ``"off"``), then
the environment variable ``MARL_EDIT_COMPILE`` where the config says ``"auto"``; ``"auto"`` is
on where a GPU runs the step (CUDA graphs) and off on CPU (the trade-off measured on a 2-core
CPU: one graph costs 1-5 minutes to compile on a cold inductor cache and about 15 s on a warm
one, for rollouts about 2-3x faster; see the README's benchmarks). Time spent compiling is
counted in :data:`STATS` (graphs, seconds) and reported by the stress job.
"""

from __future__ import annotations

import dataclasses
import os
import time
from collections.abc import Callable
from typing import Protocol, runtime_checkable

import torch

from marl_edit.errors import InputError
from marl_edit.sim import engine, idm

ENV_VAR = "MARL_EDIT_COMPILE"
MODES = ("auto", "on", "off")


@runtime_checkable
class CompilablePlanner(Protocol):
    """A planner whose ``act`` is a pure function of the observation and a tuple of tensors.

    ``act(obs)`` must equal ``act_with(obs, act_state())[0]`` followed by
    ``set_act_state(act_with(...)[1])``. ``act_with`` reads nothing of ``self`` but settings
    fixed at construction (floats, flags), makes no host sync and takes no Python branch on a
    tensor value."""

    def act_state(self) -> tuple[torch.Tensor, ...]: ...

    def act_with(
        self, obs, state: tuple[torch.Tensor, ...]
    ) -> tuple[torch.Tensor, tuple[torch.Tensor, ...]]: ...

    def set_act_state(self, state: tuple[torch.Tensor, ...]) -> None: ...


@dataclasses.dataclass
class CompileStats:
    """What compiling has cost in this process."""

    graphs: int = 0
    """Graphs compiled (a recompile counts)."""
    seconds: float = 0.0
    """Wall time of the calls that compiled [s] (tracing, inductor, the C++ compiler)."""
    steps: int = 0
    """Compiled steps run."""

    def as_dict(self) -> dict:
        return {"graphs": self.graphs, "seconds": round(self.seconds, 2), "steps": self.steps}


STATS = CompileStats()


def mode(value: str | bool | None) -> str:
    """``value`` as a mode name: None -> ``"auto"``, True -> ``"on"``, False -> ``"off"``."""
    if value is None:
        return "auto"
    if isinstance(value, bool):
        return "on" if value else "off"
    if value not in MODES:
        raise InputError(f"sim: compile must be one of {', '.join(MODES)}, got {value!r}")
    return value


def resolve(value: str | bool | None, device: torch.device | str = "cpu") -> bool:
    """Whether to compile: ``value`` as :func:`mode` reads it; ``"auto"`` defers to
    ``MARL_EDIT_COMPILE`` when set, else compiles on CUDA only."""
    name = mode(value)
    if name == "auto":
        env = os.environ.get(ENV_VAR, "").strip().lower()
        if env and env not in MODES:
            raise InputError(
                f"environment variable {ENV_VAR}: must be one of {', '.join(MODES)}, got {env!r}"
            )
        name = env or "auto"
    if name == "auto":
        return torch.device(device).type == "cuda"
    return name == "on"


def _map(x, fn: Callable, given=None):
    """``x`` with ``fn`` applied to every tensor that is not the same object as in ``given``
    (tensors, tuples and dataclasses of them, recursively; cached properties such as
    ``LaneGeometry.uniform`` kept); ``x`` itself where nothing changes."""
    if isinstance(x, torch.Tensor):
        return x if x is given else fn(x)
    if isinstance(x, tuple):
        out = tuple(_map(v, fn) for v in x)
        return x if all(a is b for a, b in zip(out, x, strict=True)) else out
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        names = [f.name for f in dataclasses.fields(x)]
        changes = {}
        for n in names:
            v = getattr(x, n)
            w = _map(v, fn, getattr(given, n, None))
            if w is not v:
                changes[n] = w
        if not changes:
            return x
        out = dataclasses.replace(x, **changes)
        out.__dict__.update({k: v for k, v in x.__dict__.items() if k not in names})
        return out
    return x


def _graph_input(t: torch.Tensor) -> torch.Tensor:
    """``t`` contiguous at offset 0 and, under ``torch.inference_mode``, an inference tensor:
    strides, offsets and dispatch keys are guarded, so a tensor made elsewhere would recompile
    the graph."""
    if t.storage_offset() or (torch.is_inference_mode_enabled() and not t.is_inference()):
        return t.clone()  # no offset; an inference tensor like the step's own outputs
    return t.contiguous()


MIN_SIZE = 2
"""Batch and region counts below this are padded on the compiled path: a dynamic shape is
specialised at 0 and 1, so a batch of one or a scene without regions would compile a graph of
its own."""


def pad_for_graph(scenario):
    """``scenario`` with at least :data:`MIN_SIZE` rows (the first repeated) and regions (invalid
    ones added, which nothing sees), and the number of its own rows."""
    rows = scenario.batch_size
    if scenario.region_box.shape[1] < MIN_SIZE:
        scenario = scenario.pad(regions=MIN_SIZE)
    if rows < MIN_SIZE:
        scenario = scenario.index([i % rows for i in range(MIN_SIZE)])
    return scenario, rows


def prepare(state: engine.SimState) -> engine.SimState:
    """``state`` ready for the compiled step: contiguous tensors, no host ``common_step``."""
    state = _map(state, _graph_input)
    if state.common_step is not None:
        state = dataclasses.replace(state, common_step=None)
    return state


def _closed_loop(state, planner, pstate):
    action, pstate = planner.act_with(engine.observe(state), pstate)
    nxt, info = engine.step(state, action)
    return nxt, info, pstate


def _step(state, action):
    return engine.step(state, action)


_COMPILED: dict = {}
BACKEND = "inductor"
"""``torch.compile``'s backend (tests trace with ``"eager"``: dynamo's graphs and guards without
inductor's minute of code generation)."""


RECOMPILE_LIMIT = 64
"""Graphs per compiled function before dynamo falls back to eager (its default, 8, is fewer
than the traffic modes x action kinds x lane layouts one process may drive)."""


def _compiled(fn: Callable, device: torch.device | str = "cpu") -> Callable:
    """``fn`` compiled once per backend and device kind: on CUDA with inductor's
    ``reduce-overhead`` mode, which replays the step's kernels as a CUDA graph."""
    cuda = torch.device(device).type == "cuda" and BACKEND == "inductor"
    key = (fn, BACKEND, cuda)
    if key not in _COMPILED:
        config = torch._dynamo.config
        config.recompile_limit = max(config.recompile_limit, RECOMPILE_LIMIT)
        # No duck sizing: sizes that happen to be equal (3 scenes, 3 lanes) get symbols of
        # their own, so the next batch does not recompile on a coincidence.
        torch.fx.experimental._config.use_duck_shape = False
        # Floats (dt, IDM parameters, bounds) are constants of the graph, not 0-d tensors made
        # anew on every call (24 of them per step, about a tenth of a small step's time).
        config.specialize_float = True
        mode = "reduce-overhead" if cuda else None
        _COMPILED[key] = torch.compile(fn, dynamic=True, backend=BACKEND, mode=mode)
    return _COMPILED[key]


def _graphs() -> int:
    from torch._dynamo.utils import counters

    return int(counters["stats"]["unique_graphs"])


def _counted(call: Callable):
    before, t0 = _graphs(), time.perf_counter()
    out = call()
    made = _graphs() - before
    if made:
        STATS.graphs += made
        STATS.seconds += time.perf_counter() - t0
    STATS.steps += 1
    return out


def stepper(
    planner,
    compile: bool,
    device: torch.device | str = "cpu",
    common_step: int | None = None,
) -> Callable[[engine.SimState], tuple]:
    """One closed-loop step ``state -> (state, info)`` with ``planner``: eager
    (``engine.step(state, planner.act(engine.observe(state)))``), or compiled (the whole loop
    for a :class:`CompilablePlanner`, ``engine.step`` alone for any other). A compiled stepper
    expects states from :func:`prepare`; ``device``: where they live (CUDA: CUDA graphs).

    ``common_step``: the step of every scenario at the first call where the batch is aligned
    (the reset state's ``common_step``, which :func:`prepare` drops); the compiled stepper then
    counts it on the host and sets ``SimState.decides`` on every call, so that steps on which
    no scenario takes a MOBIL decision run a graph without that work (two graphs per traffic
    mode: deciding and not). None: the decision runs masked on every step."""
    if not compile:
        return lambda state: engine.step(state, planner.act(engine.observe(state)))
    count = [common_step]

    def hinted(state):
        k = count[0]
        if k is None:
            return state
        count[0] = k + 1
        return dataclasses.replace(state, decides=k % idm.decision_period(state.scenario.dt) == 0)

    # A CUDA graph's outputs live in its memory pool and are overwritten by its next replay:
    # what the step made is copied out (the inputs it passed through are not).
    cuda_graphs = torch.device(device).type == "cuda" and BACKEND == "inductor"
    own = _owned if cuda_graphs else _same
    if isinstance(planner, CompilablePlanner):
        fn = _compiled(_closed_loop, device)

        def closed(state):
            pstate = tuple(t.contiguous() for t in planner.act_state())
            state = hinted(state)
            nxt, info, pstate = _counted(lambda: fn(state, planner, pstate))
            planner.set_act_state(own(pstate, ()))
            return own(nxt, state), own(info, None)

        return closed
    fn = _compiled(_step, device)

    def step_only(state):
        state = hinted(state)
        nxt, info = _counted(lambda: fn(state, planner.act(engine.observe(state))))
        return own(nxt, state), own(info, None)

    return step_only


def _same(x, _input):
    return x


def _owned(x, given):
    """``x`` with every tensor cloned that is not the same object as in ``given`` (the step's
    input, or None)."""
    return _map(x, torch.clone, given)
