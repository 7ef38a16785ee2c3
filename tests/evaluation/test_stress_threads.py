"""The stress run's automatic thread count."""

import torch

from marl_edit.evaluation import stress as S


def test_torch_threads_sets_and_restores():
    old = torch.get_num_threads()
    with S.torch_threads(1):
        assert torch.get_num_threads() == 1
    assert torch.get_num_threads() == old
    with S.torch_threads(0):  # 0: left as it is
        assert torch.get_num_threads() == old


def test_a_stress_run_leaves_the_callers_thread_count(monkeypatch):
    seen = []
    real = S.iter_chunk

    def spy(task):
        seen.append(torch.get_num_threads())
        yield from real(task)

    monkeypatch.setattr(S, "iter_chunk", spy)
    old = torch.get_num_threads()
    r = S.stress_test("idm", episodes=4, num_envs=4, seed=0, pool_size=8)
    assert r.episodes == 4
    assert seen == [S.LOCAL_THREADS]
    assert torch.get_num_threads() == old
