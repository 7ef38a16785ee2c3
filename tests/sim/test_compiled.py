"""The compiled closed loop (``sim.compiled``): the switch, one graph per traffic mode for every
batch size, the same drives as eager.

The CI tests trace with dynamo's ``eager`` backend (its graphs, guards and recompiles, without
inductor's minute of code generation per graph); the inductor tests, which compare compiled
kernels with eager within float32 rounding, are ``slow``.
"""

import dataclasses

import pytest
import torch

from marl_edit.errors import InputError
from marl_edit.planners import IDMPlanner
from marl_edit.scenario import Scenario
from marl_edit.sim import compiled, engine, idm, rollout
from marl_edit.sources.synthetic import AgentSpec, make_scenario

TRAFFIC = ("replay", "replay-idm", "idm")


def _scenes(speeds, regions: bool = False, steps: int = 41) -> Scenario:
    """One scenario per AV speed: the AV, a slower leader, a fast follower, a car beside; with
    ``regions``, a parked box 60 m ahead of the AV in every other scene (so IDM brakes and MOBIL
    pulls out around it)."""
    sc = Scenario.stack(
        [
            make_scenario(
                [
                    AgentSpec(20.0, 4.0, speed=v),
                    AgentSpec(50.0 + v, 4.0, speed=8.0),
                    AgentSpec(0.0, 4.0, speed=v + 8.0),
                    AgentSpec(25.0, 0.0, speed=v),
                ],
                steps=steps,
            )
            for v in speeds
        ]
    )
    if not regions:
        return sc
    box = torch.zeros(sc.batch_size, 1, 5)
    box[:, 0] = torch.tensor([80.0, 4.0, 0.0, 4.5, 2.0])
    valid = torch.arange(sc.batch_size)[:, None] % 2 == 0
    return sc.replace(region_box=box, region_valid=valid)


def _same(a, b) -> None:
    """Two rollouts agree bit for bit."""
    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        assert torch.equal(x, y), f.name


@pytest.fixture
def traced(monkeypatch):
    """The compiled path with dynamo's ``eager`` backend, on a fresh dynamo cache."""
    torch._dynamo.reset()
    monkeypatch.setattr(compiled, "BACKEND", "eager")
    monkeypatch.setattr(compiled, "_COMPILED", {})
    yield
    torch._dynamo.reset()


def _graphs() -> int:
    from torch._dynamo.utils import counters

    return int(counters["stats"]["unique_graphs"])


def test_the_switch(monkeypatch):
    monkeypatch.delenv(compiled.ENV_VAR, raising=False)
    assert compiled.resolve("on") and not compiled.resolve("off")
    assert compiled.resolve(True) and not compiled.resolve(False)
    assert not compiled.resolve("auto", "cpu") and compiled.resolve("auto", "cuda")
    assert not compiled.resolve(None)
    monkeypatch.setenv(compiled.ENV_VAR, "on")
    assert compiled.resolve("auto") and not compiled.resolve("off")  # the config wins over it
    monkeypatch.setenv(compiled.ENV_VAR, "sometimes")
    with pytest.raises(InputError, match="MARL_EDIT_COMPILE.*'sometimes'"):
        compiled.resolve("auto")
    with pytest.raises(InputError, match="compile must be one of"):
        compiled.mode("fast")
    assert [compiled.mode(v) for v in (None, True, False, "on")] == ["auto", "on", "off", "on"]


@pytest.mark.parametrize("traffic", TRAFFIC)
def test_padding_for_the_graph_changes_no_drive(traffic):
    """A batch of one and a scene without regions are padded (the first row repeated, invalid
    regions added): driven eagerly, the padded batch's own rows are the original's drives."""
    for sc in (_scenes([14.0]), _scenes([14.0, 22.0, 30.0], regions=True)):
        padded, rows = compiled.pad_for_graph(sc)
        assert rows == sc.batch_size
        assert padded.batch_size >= 2 and padded.region_box.shape[1] >= 2
        a = rollout(sc, IDMPlanner(), traffic=traffic, compile="off")
        b = rollout(padded, IDMPlanner(), traffic=traffic, compile="off")
        for f in dataclasses.fields(a):
            assert torch.equal(getattr(a, f.name), getattr(b, f.name)[:rows]), f.name


def test_prepare_makes_tensors_contiguous_and_keeps_what_reset_knew():
    sc = _scenes([14.0, 22.0])
    state = engine.reset(sc, traffic="idm")
    assert not state.ego_lane.is_contiguous() or state.agent_state.storage_offset()
    ready = compiled.prepare(state)
    assert ready.common_step is None and state.common_step == 0
    assert "uniform" in ready.geometry.__dict__  # known at reset: no host sync in a graph

    def tensors(obj):
        for f in dataclasses.fields(obj):
            v = getattr(obj, f.name)
            if isinstance(v, torch.Tensor):
                yield f.name, v
            elif dataclasses.is_dataclass(v):
                yield from tensors(v)

    for name, t in tensors(ready):
        assert t.is_contiguous() and t.storage_offset() == 0, name
    for (name, a), (_, b) in zip(tensors(state), tensors(ready), strict=True):
        assert torch.equal(a, b), name


# Tracing one graph takes 20-40 s here: CI traces the IDM-traffic loop (which holds the replay
# loop and adds IDM/MOBIL traffic); the other two modes are slow.
TRACED = [
    pytest.param("replay", marks=pytest.mark.slow),
    pytest.param("replay-idm", marks=pytest.mark.slow),
    "idm",
]


@pytest.mark.parametrize("traffic", TRACED)
def test_one_graph_serves_every_batch_size_bit_for_bit(traced, traffic):
    """Dynamic shapes: batches of 3, 5 and 1 scenes, with and without regions, trace one pair
    of graphs of the whole closed loop (observe, the IDM planner's act, step: one for the steps
    on which MOBIL decides, one without that work), and drive exactly as eager (strides,
    offsets, dispatch keys and coincidentally equal sizes recompile nothing)."""
    before = _graphs()
    cases = [
        _scenes([10.0, 18.0, 26.0]),
        _scenes([12.0, 16.0, 20.0, 24.0, 28.0], regions=True),
        _scenes([15.0]),
    ]
    for sc in cases:
        a = rollout(sc, IDMPlanner(), traffic=traffic, compile="on")
        b = rollout(sc, IDMPlanner(), traffic=traffic, compile="off")
        _same(a, b)
    assert _graphs() - before == 2
    assert compiled.STATS.graphs >= 2 and compiled.STATS.steps > 0


class _Eager:
    """A planner that is not compilable (as a user's plug-in): full brake, straight."""

    action_kind = IDMPlanner.action_kind

    def reset(self, scenario, geometry, mask=None):
        pass

    def act(self, obs):
        return torch.stack([torch.full_like(obs.ego[:, 0], -3.0), obs.ego[:, 0] * 0], -1)


def test_any_other_planner_runs_eager_beside_a_compiled_step(traced):
    planner = _Eager()
    assert not isinstance(planner, compiled.CompilablePlanner)
    assert isinstance(IDMPlanner(), compiled.CompilablePlanner)
    before = _graphs()
    sc = _scenes([10.0, 18.0, 26.0], regions=True)
    _same(rollout(sc, planner, compile="on"), rollout(sc, planner, compile="off"))
    assert _graphs() - before == 1


@pytest.mark.slow
@pytest.mark.parametrize("traffic", TRAFFIC)
def test_inductor_drives_as_eager_within_float_rounding(monkeypatch, traffic):
    """Inductor's fused kernels reorder a few float sums: every state within two float32
    spacings of its value (1e-5 at least: 3.05e-5 m at 256-512 m), the same collision and
    off-road flags, first collision and party hit; one pair of graphs (MOBIL deciding and not)
    for batches of 6 and 3."""
    torch._dynamo.reset()
    monkeypatch.setattr(compiled, "_COMPILED", {})
    before = _graphs()
    for sc in (_scenes([10.0, 14.0, 18.0, 22.0, 26.0, 30.0], regions=True), _scenes([9, 19, 29])):
        a = rollout(sc, IDMPlanner(), traffic=traffic, compile="on")
        b = rollout(sc, IDMPlanner(), traffic=traffic, compile="off")
        for name in ("collision", "offroad", "first_collision", "collided_with", "contact"):
            assert torch.equal(getattr(a, name), getattr(b, name)), name
        tol = max(1e-5, 2 * 2.0**-23 * b.agent_state.abs().max().item())  # 2 float32 spacings
        assert (a.agent_state - b.agent_state).abs().max() <= tol
    assert _graphs() - before == 2
    torch._dynamo.reset()


def test_cuda_graph_outputs_are_copied_out_and_inputs_passed_through():
    """What a CUDA-graph replay made is cloned (its next replay overwrites its memory pool);
    what the step passed through (the scenario, the geometry) stays the same object."""
    sc = _scenes([14.0, 22.0])
    state = engine.reset(sc)
    nxt, info = engine.step(state, torch.zeros(2, 2))
    out = compiled._owned(nxt, state)
    assert out.scenario is state.scenario and out.geometry is state.geometry
    assert out.agent_state is not nxt.agent_state
    assert torch.equal(out.agent_state, nxt.agent_state)
    assert out.geometry.__dict__.get("uniform") == state.geometry.__dict__.get("uniform")
    owned_info = compiled._owned(info, None)
    assert owned_info.collision is not info.collision
    assert torch.equal(owned_info.action, info.action)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_graphs_drive_as_eager_on_the_cpu():
    """On a GPU the compiled loop runs under CUDA graphs (inductor's reduce-overhead): the
    same flags as eager on the CPU, positions within 1e-4 m, for two batch sizes."""
    for sc in (_scenes([10.0, 14.0, 18.0, 22.0, 26.0, 30.0], regions=True), _scenes([9, 19])):
        a = rollout(sc.to("cuda"), IDMPlanner(), traffic="idm", compile="on")
        b = rollout(sc, IDMPlanner(), traffic="idm", compile="off")
        for name in ("collision", "offroad", "first_collision", "collided_with"):
            assert torch.equal(getattr(a, name).cpu(), getattr(b, name)), name
        assert (a.agent_state.cpu() - b.agent_state).abs().max() <= 1e-4


def test_the_stepper_hints_the_decision_steps_of_an_aligned_batch_only(monkeypatch):
    """The compiled stepper counts an aligned batch's step on the host and tells each step
    whether MOBIL may decide (every 10th at dt 0.1); a batch that is not aligned gets no hint
    (the decision runs masked); the engine drops the hint after one step."""
    seen = []

    def record(state, planner, pstate):
        seen.append(state.decides)
        return engine.step(state, planner.act_with(engine.observe(state), pstate)[0]) + (pstate,)

    monkeypatch.setattr(compiled, "_compiled", lambda fn, device="cpu": record)
    state = compiled.prepare(engine.reset(_scenes([14.0, 22.0]), traffic="idm"))
    planner = IDMPlanner()
    planner.reset(state.scenario, state.geometry)
    for start, want in ((8, [False, False, True, False]), (None, [None] * 4)):
        seen.clear()
        advance = compiled.stepper(planner, True, "cpu", start)
        s = state
        for _ in range(4):
            s, _info = advance(s)
            assert s.decides is None
        assert seen == want
    step = torch.tensor([0, 3, 10])
    assert idm.decision_steps(step, None, 10, False)[1] is False
    assert idm.decision_steps(step, None, 10, None)[1] is True
    mask, run = idm.decision_steps(step, 20, 10, False)  # a kept common_step wins
    assert run is True and mask.tolist() == [True, False, True]
