"""Two real recorded episodes shared by the recorder tests (played once per session)."""

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))

from highway_episode import make_core, play, stopped_car_ahead, write  # noqa: E402


@pytest.fixture(scope="session")
def episodes():
    """(safe episode, the same episode with a stopped car ahead: a collision)."""
    core = make_core()
    safe = play(core)
    crash = stopped_car_ahead(safe, core.planner, core.traffic)
    return safe, crash


@pytest.fixture(scope="session")
def folder(tmp_path_factory, episodes):
    """A folder with the two recordings (episodes 0 and 1)."""
    d = tmp_path_factory.mktemp("recordings")
    write(episodes[0], d, 0)
    write(episodes[1], d, 1)
    return d
