"""A planner's drives on fixed measurement suites, as co-training measures its planner before
and after: the held-out adversarial suite (final scenarios of an editor's episodes) and normal
traffic (highway-env reset states, reactive IDM/MOBIL).

    suite = heldout_suite(env_cfg, planner, "default", episodes=128, seed=900_000)
    drive_suite(planner, suite, env_cfg.traffic_mode)   # {"collision", "at_fault": Rate json,
                                                         #  "mean_speed": m/s}
    scenarios, obs_cfg = normal_suite(64, 50_000)
    drive_normal(planner, scenarios, obs_cfg, horizon=200)
"""

from __future__ import annotations

import dataclasses

import torch

from marl_edit.env import EditorVecEnv, EnvConfig, Pool
from marl_edit.evaluation.stats import Rate
from marl_edit.scenario import Scenario
from marl_edit.sim.planner import ActionKind, Planner
from marl_edit.sim.rollout import Rollout, rollout


def _rate(k: int, n: int) -> dict:
    """k / n with its 95 % Wilson interval (:class:`~marl_edit.evaluation.stats.Rate`)."""
    return Rate(int(k), int(n)).to_json()


def drive_suite(planner: Planner, suite: Scenario, traffic) -> dict:
    """The planner on the held-out suite (its logged window, ``traffic``): collision and
    at-fault rates (invalid drives left out), mean AV speed [m/s] over the steps driven."""
    out = rollout(suite, planner, traffic=traffic)
    valid = ~out.invalid
    return {
        "collision": _rate(int((out.collided & valid).sum()), int(valid.sum())),
        "at_fault": _rate(int((out.collided_at_fault & valid).sum()), int(valid.sum())),
        "mean_speed": mean_speed(out),
    }


def drive_normal(planner: Planner, scenarios: Scenario, obs_config, horizon: int) -> dict:
    """The planner in normal traffic (reactive IDM/MOBIL, ``horizon`` 0.1 s steps)."""
    out = rollout(scenarios, planner, horizon, traffic="idm", reactive=True, obs_config=obs_config)
    n = out.collided.numel()
    return {
        "collision": _rate(int(out.collided.sum()), n),
        "at_fault": _rate(int(out.collided_at_fault.sum()), n),
        "mean_speed": mean_speed(out),
    }


def mean_speed(out: Rollout) -> float:
    """Mean AV speed [m/s] over each drive's steps up to its first collision (inclusive)."""
    H = out.collision.shape[1]
    steps = torch.arange(H)[None, :]
    last = torch.where(
        out.collided, out.first_collision, torch.full_like(out.first_collision, H - 1)
    )
    mask = steps <= last[:, None]
    speed = out.ego[:, 1:, 3].double()
    return round(float((speed * mask).sum() / mask.sum()), 4)


def heldout_suite(
    env_cfg: EnvConfig,
    planner: Planner,
    editor: str,
    *,
    episodes: int,
    seed: int,
    pool_seed: int,
    pool: Pool | None = None,
    device: str = "cpu",
) -> Scenario:
    """Final scenarios of ``episodes`` episodes of the editor checkpoint ``editor``
    (``default`` or a path; sampled actions, episode seed and torch seed ``seed``) against
    ``planner``, as one batch (every final, not only failing ones). A highway-env pool is
    redrawn with ``pool_seed`` (unseen base scenes); another pool keeps ``pool`` (or
    ``env_cfg``'s)."""
    from marl_edit.models import editor_weights
    from marl_edit.search.editors import checkpoint_path

    env_cfg = dataclasses.replace(
        env_cfg,
        num_envs=min(env_cfg.num_envs, episodes),
        seed=seed,
        device=device,
        keep_logs=False,
    )
    if env_cfg.pool_spec.kind.is_highway_env:
        env_cfg = dataclasses.replace(env_cfg, pool_seed=pool_seed)
        pool = None
    env = EditorVecEnv(env_cfg, planner, pool=pool)
    actor, _ = editor_weights.load_actor(checkpoint_path(editor), env.get_observations(), device)
    torch.manual_seed(seed)
    finals, n = [], 0
    with torch.inference_mode():
        obs = env.get_observations()
        while n < episodes:
            obs, _, _, _ = env.step(actor(obs, stochastic_output=True))
            res = env.last_result
            if res.final_scenario is not None:
                finals.append(res.final_scenario.replace(scenario_id=()))
                n += res.final_scenario.batch_size
    suite = Scenario.stack(finals).index(list(range(episodes)))
    return suite.replace(**{k: v.clone() for k, v in suite.tensors().items()})


def normal_suite(episodes: int, seed: int, env_id: str = "highway-v0"):
    """(scenarios, observation config): the reset states of ``env_id``'s seeds ``seed ..
    seed + episodes - 1`` (:func:`~marl_edit.planners.highway_env.initial_scenarios`)."""
    from marl_edit.planners.highway_env import initial_scenarios

    sc, obs_cfg, _, _ = initial_scenarios(env_id, ActionKind.META, episodes, seed)
    return sc, obs_cfg
