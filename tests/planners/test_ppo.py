"""The ``ppo`` planner: its weights file (weights_only, errors naming file and field), its
decision schedule (the policy's meta-action every ``decision_period`` steps, IDLE between), and
the shipped weights driving the real simulator."""

import pytest
import torch

from marl_edit.env import EnvConfig, load_pool
from marl_edit.planners import PlannerSpecError, load, ppo
from marl_edit.sim import engine
from marl_edit.sim.controllers import MetaAction
from marl_edit.sim.planner import ActionKind
from marl_edit.sim.rollout import rollout
from marl_edit.sim.traffic import TrafficMode

OBS_DIM = 25  # highway-env's default Kinematics: 5 vehicles x 5 features


@pytest.fixture(scope="module")
def scenarios(tmp_path_factory):
    import os

    old = os.environ.get("MARL_EDIT_CACHE")
    os.environ["MARL_EDIT_CACHE"] = str(tmp_path_factory.mktemp("cache"))
    try:
        return load_pool(EnvConfig(pool="highway", pool_size=4)).scenarios
    finally:
        if old is None:
            del os.environ["MARL_EDIT_CACHE"]
        else:
            os.environ["MARL_EDIT_CACHE"] = old


def small_actor(seed=0):
    torch.manual_seed(seed)
    actor = ppo.build_actor(OBS_DIM, [8])
    with torch.no_grad():  # a non-trivial normaliser, so a lost buffer would show
        actor.obs_normalizer._mean.uniform_(-0.5, 0.5)
        actor.obs_normalizer._std.uniform_(0.5, 2.0)
    return actor


def write(path, actor=None, period=10, **kw):
    return ppo.save_weights(
        path,
        actor or small_actor(),
        hidden_dims=[8],
        activation="elu",
        decision_period=period,
        **kw,
    )


def test_weights_round_trip_with_weights_only(tmp_path):
    actor = small_actor()
    path = write(tmp_path / "p.pt", actor, period=7, meta={"seed": 3})
    raw = torch.load(path, weights_only=True)
    assert raw["format"] == ppo.FORMAT and raw["meta"] == {"seed": 3}
    planner = ppo.PPOPlanner.from_file(path)
    assert planner.decision_period == 7 and planner.action_kind is ActionKind.META
    x = torch.rand(6, 5, 5)
    with torch.no_grad():
        want = actor.mlp(actor.obs_normalizer(x.reshape(6, -1)))
    assert torch.equal(planner.logits(x), want)


@pytest.mark.parametrize(
    "corrupt, match",
    [
        (lambda d: d.update(format="other"), "field 'format'"),
        (lambda d: d.update(version=9), "field 'version'"),
        (lambda d: d.update(decision_period=0), "field 'decision_period'"),
        (lambda d: d.update(obs_dim=24), "field 'obs_dim' is 24"),
        (lambda d: d.update(hidden_dims=[8, -1]), "field 'hidden_dims'"),
        (
            lambda d: d["state_dict"].update({"mlp.0.bias": torch.full((8,), float("nan"))}),
            "field 'state_dict.mlp.0.bias' is not a finite tensor",
        ),
        (lambda d: d["state_dict"].pop("mlp.0.bias"), "field 'state_dict' does not fit"),
    ],
)
def test_a_bad_weights_file_names_the_file_and_field(tmp_path, corrupt, match):
    path = write(tmp_path / "p.pt")
    data = torch.load(path, weights_only=True)
    corrupt(data)
    torch.save(data, path)
    with pytest.raises(ppo.PlannerWeightsError, match=match) as e:
        ppo.PPOPlanner.from_file(path)
    assert str(path) in str(e.value)


def test_a_missing_or_foreign_file_is_a_clear_error(tmp_path):
    with pytest.raises(ppo.PlannerWeightsError, match="no such PPO planner weights file"):
        ppo.PPOPlanner.from_file(tmp_path / "none.pt")
    (tmp_path / "junk.pt").write_bytes(b"not torch")
    with pytest.raises(ppo.PlannerWeightsError, match="junk.pt: not a readable"):
        ppo.PPOPlanner.from_file(tmp_path / "junk.pt")


def test_the_policy_decides_every_period_and_idles_between(scenarios, tmp_path):
    planner = ppo.PPOPlanner.from_file(write(tmp_path / "p.pt", period=3))
    cfg = engine.SimConfig(ActionKind.META)
    with torch.inference_mode():
        state = engine.reset(scenarios, cfg, traffic=TrafficMode.IDM, horizon=10)
        idle = torch.full((4,), int(MetaAction.IDLE))
        for k in range(7):
            obs = engine.observe(state)
            a = planner.act(obs)
            assert a.shape == (4,) and a.dtype == torch.long
            if k % 3 == 0:
                assert torch.equal(a, planner.logits(obs.kinematics).argmax(-1))
            else:
                assert torch.equal(a, idle)
            state, _ = engine.step(state, a)


def test_sampling_is_seeded(scenarios, tmp_path):
    path = write(tmp_path / "p.pt", period=1)
    runs = []
    for _ in range(2):
        planner = ppo.PPOPlanner.from_file(path, greedy=False, seed=5)
        out = rollout(scenarios, planner, 12, traffic="idm", reactive=True)
        runs.append(out.ego)
    assert torch.equal(runs[0], runs[1])


def test_the_shipped_planner_loads_and_drives(scenarios):
    assert ppo.SHIPPED.stat().st_size < 2_000_000
    torch.load(ppo.SHIPPED, weights_only=True)
    planner = load("ppo")
    assert isinstance(planner, ppo.PPOPlanner) and planner.action_kind is ActionKind.META
    out = rollout(scenarios, planner, 30, traffic="idm", reactive=True)
    assert out.ego.shape[:2] == (4, 31) and bool(torch.isfinite(out.ego).all())
    assert not out.invalid.any()


def test_missing_shipped_weights_name_the_file_and_the_command(monkeypatch, tmp_path):
    monkeypatch.setattr(ppo, "SHIPPED", tmp_path / "planner_ppo.pt")
    with pytest.raises(PlannerSpecError, match=r"planner 'ppo': .*planner_ppo.pt.*--install"):
        load("ppo")
