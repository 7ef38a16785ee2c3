"""The steppable simulator: rollout == a loop of step, masked resets, per-scenario clocks."""

import dataclasses

import pytest
import torch

from marl_edit.errors import InputError
from marl_edit.planners import IDMPlanner
from marl_edit.scenario import Scenario
from marl_edit.sim import SimConfig, observe, reset, reset_where, rollout, step
from marl_edit.sources.synthetic import AgentSpec, make_scenario


def _scenes(speeds, gap=30.0, steps=61):
    """One scenario per AV speed: the AV, a slower leader, a fast follower and a car beside."""
    return Scenario.stack(
        [
            make_scenario(
                [
                    AgentSpec(20.0, 4.0, speed=v),
                    AgentSpec(20.0 + gap + v, 4.0, speed=8.0),
                    AgentSpec(0.0, 4.0, speed=v + 8.0),
                    AgentSpec(25.0, 0.0, speed=v),
                ],
                steps=steps,
            )
            for v in speeds
        ]
    )


def _tensors(obj, prefix=""):
    """Every tensor of a (nested) dataclass, by dotted name."""
    out = {}
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        if isinstance(v, torch.Tensor):
            out[prefix + f.name] = v
        elif dataclasses.is_dataclass(v) and not isinstance(v, type):
            out.update(_tensors(v, prefix + f.name + "."))
    return out


@pytest.mark.parametrize("reactive", [False, True])
def test_rollout_is_a_loop_of_step_bit_for_bit(reactive):
    sc = _scenes([10.0, 18.0, 26.0])
    r = rollout(sc, IDMPlanner(), reactive=reactive)
    planner = IDMPlanner()
    state = reset(sc, SimConfig(planner.action_kind), reactive=reactive)
    planner.reset(state.scenario, state.geometry)
    ego, actions, coll = [state.agent_state[:, 0]], [], []
    for _ in range(state.horizon):
        state, info = step(state, planner.act(observe(state)))
        ego.append(state.agent_state[:, 0])
        actions.append(info.action)
        coll.append(info.collision)
    assert torch.equal(r.ego, torch.stack(ego, 1))
    assert torch.equal(r.ego_action, torch.stack(actions, 1))
    assert torch.equal(r.collision, torch.stack(coll, 1))
    assert torch.equal(r.first_collision, state.first_collision)
    assert torch.equal(r.collided_with, state.collided_with)
    assert bool(state.done.all())


def test_masked_reset_leaves_the_other_half_untouched():
    sc = _scenes([10.0, 14.0, 18.0, 22.0])
    other = _scenes([30.0, 5.0, 25.0, 12.0], gap=15.0)
    mask = torch.tensor([True, False, True, False])
    planner = IDMPlanner()
    state = reset(sc, reactive=True)
    planner.reset(state.scenario, state.geometry)
    for _ in range(7):
        state = step(state, planner.act(observe(state)))[0]
    before = _tensors(state)
    new = reset_where(state, mask, other, reactive=True)
    planner.reset(new.scenario, new.geometry, mask)
    after = _tensors(new)
    fresh = _tensors(reset(other.index(torch.tensor([0, 2])), reactive=True))
    for name, old in before.items():
        if name.startswith("scenario.") or name == "box_table":
            continue
        dim = 1 if name.startswith("logged_") else 0
        keep = torch.tensor([1, 3])
        assert torch.equal(after[name].index_select(dim, keep), old.index_select(dim, keep)), name
        if name in fresh and not name.startswith("geometry."):
            got = after[name].index_select(dim, torch.tensor([0, 2]))
            assert torch.equal(got, fresh[name]), name
    assert new.step.tolist() == [0, 7, 0, 7] and new.common_step is None
    assert torch.equal(new.scenario.agent_xy[1], sc.agent_xy[1])
    assert torch.equal(new.scenario.agent_xy[0], other.agent_xy[0])

    # Carry on: rows 1 and 3 go on exactly as if nothing had been reset, rows 0 and 2 run as
    # freshly started scenarios.
    ref, ref_planner = reset(sc, reactive=True), IDMPlanner()
    ref_planner.reset(ref.scenario, ref.geometry)
    for _ in range(7 + 12):
        ref = step(ref, ref_planner.act(observe(ref)))[0]
    re, re_planner = reset(other, reactive=True), IDMPlanner()
    re_planner.reset(re.scenario, re.geometry)
    for _ in range(12):
        new = step(new, planner.act(observe(new)))[0]
        re = step(re, re_planner.act(observe(re)))[0]
    for i in (1, 3):
        assert torch.equal(new.agent_state[i], ref.agent_state[i])
        assert new.first_collision[i] == ref.first_collision[i]
    for i in (0, 2):
        assert torch.equal(new.agent_state[i], re.agent_state[i])
        assert new.collided[i] == re.collided[i]


def test_done_at_the_horizon_and_on_collision():
    # AV at 10 m/s towards a stopped car 30 m ahead: bumpers meet at step index 24
    sc = make_scenario([AgentSpec(0.0, 4.0, speed=10.0), AgentSpec(30.0, 4.0)], steps=51)
    state = reset(sc, horizon=40)
    coast = torch.zeros(1, 2)
    for k in range(40):
        assert state.done.item() == (k > 24)
        state, info = step(state, coast)
        assert info.new_collision.item() == (k == 24)
        if k == 24:
            assert state.done.item() and state.collided_with.item() == 1
    assert state.first_collision.item() == 24 and state.step.item() == 40
    # without the car, only the horizon ends it
    free = reset(
        sc.replace(agent_valid=sc.agent_valid & (torch.arange(2) == 0)[:, None]), horizon=3
    )
    for _ in range(3):
        assert not free.done.item()
        free = step(free, coast)[0]
    assert free.done.item() and not free.collided.item()


def test_reset_where_refuses_mismatched_input():
    sc = _scenes([10.0, 20.0])
    state = reset(sc)
    with pytest.raises(InputError, match="mask must be"):
        reset_where(state, torch.tensor([True]), sc)
    with pytest.raises(InputError, match="shapes"):
        reset_where(state, torch.tensor([True, False]), _scenes([10.0, 20.0], steps=41))
    assert reset_where(state, torch.tensor([False, False]), sc) is state


def test_reset_refuses_non_finite_values_under_a_valid_mask():
    sc = _scenes([10.0, 20.0])
    xy = sc.agent_xy.clone()
    xy[1, 2, sc.t_now + 3, 0] = float("nan")  # a valid future step of agent 2 in scenario 1
    with pytest.raises(InputError, match="sim.reset.*agent_xy"):
        reset(sc.replace(agent_xy=xy))
    # under a False mask the same NaN is allowed and changes nothing
    valid = sc.agent_valid.clone()
    valid[1, 2, sc.t_now + 3] = False
    masked = reset(sc.replace(agent_xy=xy, agent_valid=valid))
    assert torch.isfinite(masked.logged_state).all()


@pytest.mark.parametrize("reactive", [False, True])
def test_one_projection_onto_the_lanes_per_step(reactive, monkeypatch):
    # observe, IDMPlanner.act and step read the state's LaneCoords: the agents are projected
    # onto the lanes once per step (project_points), never point by point again; no host sync
    # (Tensor.__bool__ / .item()) happens inside them on an aligned batch.
    from marl_edit.geometry import lanes as L

    sc = _scenes([10.0, 18.0, 26.0])
    planner = IDMPlanner()
    state = reset(sc, SimConfig(planner.action_kind), reactive=reactive)
    planner.reset(state.scenario, state.geometry)
    calls = {"points": 0, "other": 0, "sync": 0}
    points, project, many = L.project_points, L.project, L.project_many

    def count(key, fn):
        def wrapped(*a, **k):
            calls[key] += 1
            return fn(*a, **k)

        return wrapped

    monkeypatch.setattr(L, "project_points", count("points", points))
    monkeypatch.setattr(L, "project", count("other", project))
    monkeypatch.setattr(L, "project_many", count("other", many))
    monkeypatch.setattr(torch.Tensor, "__bool__", count("sync", torch.Tensor.__bool__))
    monkeypatch.setattr(torch.Tensor, "item", count("sync", torch.Tensor.item))
    for _ in range(12):  # past a MOBIL decision step (every 10)
        obs = observe(state)
        obs.kinematics  # noqa: B018
        state, _ = step(state, planner.act(obs))
    assert calls == {"points": 12, "other": 0, "sync": 0}
    n_points = sc.num_agents + sc.region_box.shape[1]  # agents, then region centres
    assert state.lane_coords.s.shape == (3, state.geometry.lane_length.shape[1], n_points)
