"""The ``il`` planner: its weights file (weights_only load, clear errors), its closed loop in the
real simulator on hand-built scenes and NGSIM train windows, partial resets, the shipped
weights, and its open-loop reference trajectory."""

import pytest
import torch

from marl_edit.models.vectornet import VectorNetConfig
from marl_edit.planners import imitation as IL
from marl_edit.planners.loader import load
from marl_edit.scenario import Scenario
from marl_edit.sim import engine
from marl_edit.sim.planner import ActionKind
from marl_edit.sim.rollout import rollout
from marl_edit.sources.synthetic import AgentSpec, make_scenario

TINY = VectorNetConfig(hidden=16, subgraph_layers=2, global_layers=1, heads=4, ffn=32)


def tiny_model(seed: int = 0) -> IL.ILModel:
    torch.manual_seed(seed)
    return IL.ILModel(TINY, IL.ILConfig(horizon=15, hidden=16)).eval()


def scenes(n: int = 3) -> Scenario:
    """n straight-road scenes: the AV at 10 + 2 i m/s behind a leader 40 m ahead, 1 s of past."""
    rows = [
        make_scenario(
            [AgentSpec(0.0, 4.0, speed=10.0 + 2 * i), AgentSpec(40.0, 4.0, speed=12.0)],
            steps=41,
            t_now=10,
        )
        for i in range(n)
    ]
    return Scenario.stack(rows)


def test_weights_round_trip_with_weights_only(tmp_path):
    model = tiny_model()
    path = IL.save_weights(model, tmp_path / "il.pt", meta={"note": "x"})
    data = torch.load(path, weights_only=True)
    assert data["format"] == IL.WEIGHTS_FORMAT and data["version"] == IL.WEIGHTS_VERSION
    back = IL.load_weights(path)
    assert back.cfg == model.cfg and back.encoder.cfg == model.encoder.cfg
    for k, v in model.state_dict().items():
        assert torch.equal(v, back.state_dict()[k]), k
    assert IL.load_meta(path) == {"note": "x"}


@pytest.mark.parametrize(
    "content, match",
    [
        (b"not a torch file", "not a readable IL planner weights file"),
        ({"format": "something.else", "version": 1}, "field 'format'"),
        ({"format": IL.WEIGHTS_FORMAT, "version": 99}, "field 'version'"),
        ({"format": IL.WEIGHTS_FORMAT, "version": 1, "config": {}}, "field 'encoder_config'"),
    ],
)
def test_bad_file_names_the_file(tmp_path, content, match):
    path = tmp_path / "bad.pt"
    if isinstance(content, bytes):
        path.write_bytes(content)
    else:
        torch.save(content, path)
    with pytest.raises(IL.ILWeightsError, match=match) as e:
        IL.load_weights(path)
    assert str(path) in str(e.value)


def test_state_dict_that_does_not_fit_is_refused(tmp_path):
    path = IL.save_weights(tiny_model(), tmp_path / "il.pt")
    data = torch.load(path, weights_only=True)
    data["state_dict"].pop(next(iter(data["state_dict"])))
    torch.save(data, path)
    with pytest.raises(IL.ILWeightsError, match="field 'state_dict' does not fit"):
        IL.load_weights(path)


def test_missing_file_names_it(tmp_path):
    with pytest.raises(IL.ILWeightsError, match="no IL planner weights"):
        IL.default(tmp_path / "nope.pt")


def test_drives_hand_built_scenes_closed_loop():
    sc = scenes(3)
    planner = IL.ILPlanner(tiny_model())
    assert planner.action_kind is ActionKind.CONTINUOUS
    out = rollout(sc, planner, 20)
    assert out.ego.shape == (3, 21, 4) and out.ego_action.shape == (3, 20, 2)
    assert torch.isfinite(out.ego).all() and torch.isfinite(out.ego_action).all()
    # the plan starts at the AV's speed extrapolation: it moves forward
    assert (out.ego[:, -1, 0] > out.ego[:, 0, 0] + 10).all()


def test_history_is_the_simulated_past():
    sc = scenes(2)
    planner = IL.ILPlanner(tiny_model())
    state = engine.reset(sc, engine.SimConfig(ActionKind.CONTINUOUS))
    planner.reset(state.scenario, state.geometry)
    logged = planner.state.clone()
    for _ in range(3):
        state, _ = engine.step(state, planner.act(engine.observe(state)))
    obs = engine.observe(state)
    planner.act(obs)
    # the newest history step is the simulator's state; the logged 'now' is three steps back
    assert torch.allclose(planner.state[:, :, -1], obs.agent_state.to(planner.state.dtype))
    assert torch.equal(planner.state[:, :, -4], logged[:, :, -1])


def test_partial_reset_keeps_other_rows():
    sc = scenes(3)
    planner = IL.ILPlanner(tiny_model())
    state = engine.reset(sc, engine.SimConfig(ActionKind.CONTINUOUS))
    planner.reset(state.scenario, state.geometry)
    for _ in range(7):
        state, _ = engine.step(state, planner.act(engine.observe(state)))
    before = (planner.state.clone(), planner.plan.clone(), planner.plan_step.clone())
    mask = torch.tensor([False, True, False])
    planner.reset(state.scenario, state.geometry, mask)
    fresh, _ = IL.logged_history(state.scenario, planner.cfg.history)
    keep = ~mask
    assert torch.equal(planner.state[keep], before[0][keep])
    assert torch.equal(planner.plan[keep], before[1][keep])
    assert torch.equal(planner.plan_step[keep], before[2][keep])
    assert torch.equal(planner.state[1], fresh[1]) and planner.plan_step[1] == -1


def test_reference_trajectory_starts_at_the_av():
    sc = scenes(2)
    model = tiny_model()
    xy, valid = IL.reference_trajectory(model, sc)
    assert xy.shape == (2, 15, 2) and valid.all()
    av = sc.agent_xy[:, 0, int(sc.t_now)]
    # first waypoint ~ one step of travel from the AV's position now
    assert ((xy[:, 0] - av).norm(dim=-1) < 3.0).all()


def test_agent_l2_takes_the_plan_for_that_agent_in_the_av_slot():
    """as_av swaps the agent into slot 0 (twice is the identity); agent_l2_to_il of agent 1 is
    the distance of its logged future to the IL plan from the swapped view; agent 0 is the AV's
    own; an agent not valid at now gives NaN; an edited agent changes only its own row."""
    sc = scenes(3)
    model = tiny_model()
    one = torch.ones(3, dtype=torch.long)
    view = IL.as_av(sc, one)
    assert torch.equal(view.agent_xy[:, 0], sc.agent_xy[:, 1])
    assert torch.equal(view.agent_xy[:, 1], sc.agent_xy[:, 0])
    assert torch.equal(IL.as_av(view, one).agent_xy, sc.agent_xy)
    l2 = IL.agent_l2_to_il(model, sc, one)
    ref, ok = IL.reference_trajectory(model, view)
    t0 = int(sc.t_now)
    want = (view.agent_xy[:, 0, t0 + 1 : t0 + 16].double() - ref.double()).norm(dim=-1).mean(1)
    torch.testing.assert_close(l2, want)
    av = IL.agent_l2_to_il(model, sc, torch.zeros(3, dtype=torch.long))
    assert torch.isfinite(av).all() and not torch.equal(av, l2)
    gone = sc.replace(
        agent_valid=sc.agent_valid.clone().index_put_(
            (torch.tensor([1]), torch.tensor([1]), torch.tensor([t0])), torch.tensor(False)
        )
    )
    out = IL.agent_l2_to_il(model, gone, one)
    assert torch.isnan(out[1]) and torch.isfinite(out[[0, 2]]).all()
    bent = sc.agent_xy.clone()
    bent[2, 1, t0 + 1 :, 1] += 2.0  # 2 m to the side over the whole future
    moved = IL.agent_l2_to_il(model, sc.replace(agent_xy=bent), one)
    assert torch.equal(moved[:2], l2[:2]) and moved[2] != l2[2]


def test_shipped_weights_load_weights_only_and_drive():
    assert IL.SHIPPED_WEIGHTS.is_file(), "the package ships planner_il.pt"
    assert IL.SHIPPED_WEIGHTS.stat().st_size < 2_000_000
    torch.load(IL.SHIPPED_WEIGHTS, weights_only=True)
    planner = load("il")
    assert isinstance(planner, IL.ILPlanner)
    out = rollout(scenes(2), planner, 15)
    assert torch.isfinite(out.ego).all()


def test_drives_ngsim_train_windows():
    from marl_edit.jobs.train_windows import ngsim_train

    ds = ngsim_train()
    if ds is None:
        pytest.skip("no NGSIM train data (set MARL_EDIT_DATA or build marl-edit data build)")
    sc = ds.windows.index(torch.arange(8))
    planner = IL.ILPlanner(tiny_model())
    out = rollout(sc, planner, 20)
    assert out.ego.shape == (8, 21, 4) and torch.isfinite(out.ego).all()
    assert torch.isfinite(out.ego_action).all()


def test_a_nan_weight_names_the_file_and_tensor(tmp_path):
    path = IL.save_weights(tiny_model(), tmp_path / "il.pt")
    data = torch.load(path, weights_only=True)
    key = next(k for k, v in data["state_dict"].items() if v.is_floating_point())
    data["state_dict"][key] = torch.full_like(data["state_dict"][key], float("nan"))
    torch.save(data, path)
    with pytest.raises(
        IL.ILWeightsError, match=rf"il.pt: field 'state_dict.{key}' is not a finite"
    ):
        IL.load_weights(path)
