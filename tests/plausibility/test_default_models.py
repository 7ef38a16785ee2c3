"""The shipped default models: load with weights_only=True, tell real from corrupted futures."""

import pytest
import torch

from marl_edit.plausibility import default_model_path, load_default
from marl_edit.plausibility.base import MODEL_FORMAT
from marl_edit.plausibility.evaluation import reverse, roc_auc, teleport, zigzag
from marl_edit.sources import commonroad
from marl_edit.sources.dataset import WindowConfig, cut_windows

KINDS = ["cvae", "ar"]


@pytest.fixture(autouse=True)
def _one_thread():
    """Two threads on two shared cores stall in OpenMP barriers when a neighbour is busy."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.mark.parametrize("kind", KINDS)
def test_default_file_is_plain_data_and_small(kind):
    path = default_model_path(kind)
    assert path.is_file(), f"{path} missing: run the pretraining and copy the model files"
    raw = torch.load(path, weights_only=True)
    assert raw["format"] == MODEL_FORMAT and raw["kind"] == kind
    assert raw["normalizer"] is not None
    assert path.stat().st_size < 5e6
    model = load_default(kind)
    assert model.kind.value == kind and not model.training


@pytest.fixture(scope="module")
def heldout_windows():
    root = commonroad.default_data_dir()
    if root is None:
        pytest.skip("NGSIM CommonRoad data not found (set MARL_EDIT_DATA or add ../shared/data)")
    files = sorted((root / "heldout").glob("USA_US101-*.xml"))
    if not files:
        pytest.skip(f"no US-101 held-out file in {root / 'heldout'}")
    rec = commonroad.load(files[0], ego="longest")
    win, _ = cut_windows(rec, WindowConfig(stride=20, min_speed=3.0))
    return win.index(list(range(min(48, win.batch_size))))


@pytest.mark.data
@pytest.mark.parametrize("kind", KINDS)
def test_default_model_separates_real_from_corrupted(kind, heldout_windows):
    model = load_default(kind)
    win = heldout_windows
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        real = model.score(win, 0)
        for bad_sc in (reverse(win), teleport(win, generator=g), zigzag(win)):
            bad = model.score(bad_sc, 0)
            assert roc_auc(bad, real) > 0.9
            assert (bad > real).float().mean() > 0.9
            assert model.reward(bad_sc, 0).mean() < model.reward(win, 0).mean()
