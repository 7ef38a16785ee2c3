"""HookedVecEnv: steps the inner env, then each hook in order with that step's rewards, dones
and extras; everything else is the inner env's, the env itself untouched."""

import torch
from tensordict import TensorDict

from marl_edit.training.hooked_env import HookedVecEnv


class CountingEnv:
    """A 3-row env whose reward is the step count and whose rows end every second step."""

    num_envs, num_actions, max_episode_length, device, cfg = 3, 1, 2, "cpu", {"name": "x"}

    def __init__(self):
        self.t = 0
        self.episode_length_buf = torch.zeros(3, dtype=torch.long)

    def get_observations(self):
        return TensorDict({"policy": torch.full((3, 1), float(self.t))}, batch_size=[3])

    def reset(self, seed=None):
        self.t = 0 if seed is None else seed
        return self.get_observations()

    def step(self, actions):
        self.t += 1
        done = torch.full((3,), self.t % 2 == 0, dtype=torch.long)
        extras = {"time_outs": torch.zeros(3, dtype=torch.bool), "log": {}}
        return self.get_observations(), torch.full((3,), float(self.t)), done, extras


def test_each_hook_sees_each_step_in_order():
    inner, seen = CountingEnv(), []
    env = HookedVecEnv(
        inner,
        lambda r, d, ex: seen.append(("a", float(r[0]), int(d.sum()))),
        lambda r, d, ex: seen.append(("b", float(r[0]), sorted(ex))),
    )
    assert (env.num_envs, env.num_actions, env.max_episode_length, env.cfg) == (
        3,
        1,
        2,
        {"name": "x"},
    )
    obs, r, d, ex = env.step(torch.zeros(3, 1))
    assert float(obs["policy"][0, 0]) == 1.0 and float(r[0]) == 1.0 and d.sum() == 0
    env.step(torch.zeros(3, 1))
    assert seen == [
        ("a", 1.0, 0),
        ("b", 1.0, ["log", "time_outs"]),
        ("a", 2.0, 3),
        ("b", 2.0, ["log", "time_outs"]),
    ]
    assert type(inner).step is CountingEnv.step and "step" not in vars(inner)  # untouched


def test_everything_else_is_the_inner_envs():
    inner = CountingEnv()
    env = HookedVecEnv(inner)
    assert float(env.reset(seed=5)["policy"][0, 0]) == 5.0 and inner.t == 5
    env.episode_length_buf = torch.tensor([1, 0, 1])
    assert inner.episode_length_buf.tolist() == [1, 0, 1]
    assert env.episode_length_buf is inner.episode_length_buf
    assert env.inner is inner and float(env.get_observations()["policy"][0, 0]) == 5.0
