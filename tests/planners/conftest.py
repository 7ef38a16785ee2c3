"""Shared by the planner tests: a small pool of highway-env scenes, built once per module in
its own cache folder."""

import os

import pytest


@pytest.fixture(scope="module")
def scenarios(tmp_path_factory):
    """Four highway-env base scenes (a batch of 4), cached in a temporary folder."""
    from marl_edit.env import EnvConfig, load_pool

    old = os.environ.get("MARL_EDIT_CACHE")
    os.environ["MARL_EDIT_CACHE"] = str(tmp_path_factory.mktemp("cache"))
    try:
        pool = load_pool(EnvConfig(pool="highway", pool_size=4))
    finally:
        if old is None:
            del os.environ["MARL_EDIT_CACHE"]
        else:
            os.environ["MARL_EDIT_CACHE"] = old
    return pool.scenarios
