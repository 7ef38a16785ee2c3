"""Plug-in planners that brake gently, 10 ms per ``act``; at the ``$MARL_EDIT_TEST_CALLS``-th
act of the process (the jobs build a planner per phase and chunk) they touch the file
``$MARL_EDIT_TEST_MARKER`` and sleep 2 s in that act, where a test's SIGINT then lands.
``SwallowsCtrlC`` catches the KeyboardInterrupt that a Ctrl-C raises in its sleep and drives
on."""

import os
import time
from pathlib import Path

import torch


class SlowBrake:
    calls = 0
    """Act calls in this process, all instances together."""

    def _sleep(self, seconds: float) -> None:
        time.sleep(seconds)

    def act(self, obs):
        SlowBrake.calls += 1
        marker = os.environ.get("MARL_EDIT_TEST_MARKER")
        if marker and SlowBrake.calls == int(os.environ.get("MARL_EDIT_TEST_CALLS", "1")):
            Path(marker).touch()
            self._sleep(2.0)
        else:
            self._sleep(0.01)
        out = torch.zeros(obs.ego.shape[0], 2, dtype=obs.ego.dtype)
        out[:, 0] = -1.0
        return out


class SwallowsCtrlC(SlowBrake):
    def _sleep(self, seconds: float) -> None:
        try:
            time.sleep(seconds)
        except KeyboardInterrupt:
            pass
