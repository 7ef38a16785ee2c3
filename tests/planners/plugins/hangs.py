"""Plug-in planners whose calls never return: ``act`` or ``reset`` loops forever in pure Python
or sleeps for an hour, each with a time limit of 0.5 s (``time_limit_s``)."""

import time

import torch


class HangsInAct:
    time_limit_s = 0.5

    def act(self, obs):
        n = 0
        while True:
            n += 1


class HangsInReset:
    time_limit_s = 0.5

    def reset(self, scenario, geometry):
        while True:
            pass

    def act(self, obs):
        return torch.zeros(obs.ego.shape[0], 2, dtype=obs.ego.dtype)


class SleepsInAct:
    time_limit_s = 0.5

    def act(self, obs):
        time.sleep(3600)


class SwallowsTheInterruption:
    """Catches the interruption, carries on and returns after 1.5 s: a call past its limit all
    the same."""

    time_limit_s = 0.5

    def act(self, obs):
        t = time.monotonic()
        while time.monotonic() - t < 1.5:
            try:
                while time.monotonic() - t < 1.5:
                    pass
            except BaseException:  # noqa: BLE001 - the point of this plug-in
                pass
        return torch.zeros(obs.ego.shape[0], 2, dtype=obs.ego.dtype)


class HangsInWorkers:
    """Drives (brakes) in the job's own process, loops forever in a worker process of
    ``stress --workers``: its bases drive, its stressed episodes hang."""

    time_limit_s = 0.5

    def act(self, obs):
        import multiprocessing

        while multiprocessing.parent_process() is not None:
            pass
        out = torch.zeros(obs.ego.shape[0], 2, dtype=obs.ego.dtype)
        out[:, 0] = -1.0
        return out
