"""Hand-built scenes and tiny untrained models for the plausibility tests, tools and examples."""

from __future__ import annotations

import math

import torch

from marl_edit.plausibility.autoregressive import ARConfig, ARModel
from marl_edit.plausibility.cvae import CVAE, CVAEConfig
from marl_edit.plausibility.features import FeatureConfig
from marl_edit.scenario import Scenario
from marl_edit.sources.synthetic import AgentSpec, make_scenario, straight_road

FEATURES = FeatureConfig(max_agents=4, max_lanes=4, lane_points=6)


def tiny(kind: str, seed: int = 0, log_std: float = -3.0):
    """An untrained small model (fast to build and run).

    Its output log-stds start near ``log_std`` (sigma ~ 0.07 m) instead of 0, so that its scores
    react to centimetre changes like a trained model's do.
    """
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        if kind == "cvae":
            m = CVAE(CVAEConfig(features=FEATURES, dim=16, heads=2, hidden=32, z_dim=4))
            last = m.decoder[-1]
            with torch.no_grad():
                last.bias.view(-1, 4)[:, 2:] = log_std
        else:
            m = ARModel(ARConfig(features=FEATURES, dim=16, heads=2, hidden=16))
            with torch.no_grad():
                m.head[-1].bias[2:] = log_std
    return m.eval()


def traffic(n: int = 6, seed: int = 0, dtype=torch.float64) -> Scenario:
    """n scenarios on a 3-lane straight road, 4 cars each, 1 s history + 5 s future."""
    g = torch.Generator().manual_seed(seed)
    out = []
    for _ in range(n):
        u = torch.rand(12, generator=g, dtype=torch.float64).tolist()
        agents = [
            AgentSpec(0.0, 4.0, speed=10 + 10 * u[0], accel=2 * u[1] - 1),
            AgentSpec(25 + 10 * u[2], 4.0, speed=8 + 10 * u[3]),
            AgentSpec(-20 + 40 * u[4], 0.0, speed=12 + 6 * u[5], accel=u[6] - 0.5),
            AgentSpec(-30 + 60 * u[7], 8.0, speed=5 + 20 * u[8]),
        ]
        out.append(make_scenario(agents, straight_road(3), steps=61, t_now=10, dtype=dtype))
    return Scenario.stack(out)


def transform(sc: Scenario, angle: float, shift: tuple[float, float]) -> Scenario:
    """Rotate the whole scene by ``angle`` about the origin, then translate by ``shift``."""
    c, s = math.cos(angle), math.sin(angle)
    rot = torch.tensor([[c, -s], [s, c]], dtype=sc.dtype)
    off = torch.tensor(shift, dtype=sc.dtype)

    def tf(xy):
        return xy @ rot.T + off

    box = sc.region_box.clone()
    box[..., :2] = tf(box[..., :2])
    box[..., 2] = box[..., 2] + angle
    return sc.replace(
        agent_xy=tf(sc.agent_xy) * sc.agent_valid[..., None],
        agent_yaw=sc.agent_yaw + angle,
        lane_xy=tf(sc.lane_xy) * sc.lane_valid[..., None],
        region_box=box,
    )
