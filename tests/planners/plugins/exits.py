"""Plug-in planners that call ``sys.exit()``: in ``act`` (code 0: a job that let it through
ended silently with exit code 0) and in ``reset``."""

import sys

import torch


class ExitOnAct:
    def act(self, obs):
        sys.exit(0)


class ExitOnReset:
    def reset(self, scenario, geometry):
        sys.exit(3)

    def act(self, obs):
        return torch.zeros(obs.ego.shape[0], 2, dtype=obs.ego.dtype)


class ExitOnInit:
    def __init__(self):
        sys.exit(4)

    def act(self, obs):
        return torch.zeros(obs.ego.shape[0], 2)
