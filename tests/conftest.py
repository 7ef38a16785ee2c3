"""Shared test set-up."""

import pytest

from marl_edit.sources.highway import preserve_idm_class_params


@pytest.fixture(autouse=True)
def _isolate_highway_env_class_state():
    """highway-env's MergeEnv rewrites IDMVehicle class attributes on reset; keep each test's
    highway-env traffic independent of which tests ran before it."""
    with preserve_idm_class_params():
        yield
