"""Count host syncs: the tensor-to-Python reads (``bool``, ``item``, ``tolist``, ...) a call makes.

On the CPU these cost little, on a GPU each one waits for the device; the entry checks promise
at most one per call, and the tests hold them to it with :func:`count_host_syncs`.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import torch

READS = ("__bool__", "__int__", "__float__", "__index__", "item", "tolist", "nonzero", "numpy")
"""Tensor methods that bring a value to the host (``nonzero`` needs its output size)."""


@contextlib.contextmanager
def count_host_syncs() -> Iterator[list[int]]:
    """``with count_host_syncs() as n: ...``; afterwards ``n[0]`` is the number of reads.

    Patches the methods of ``torch.Tensor`` named in :data:`READS` for the duration (not
    thread-safe; for tests).
    """
    count = [0]
    originals = {name: getattr(torch.Tensor, name) for name in READS}

    def counted(method):
        def read(self, *args, **kwargs):
            count[0] += 1
            return method(self, *args, **kwargs)

        return read

    try:
        for name, method in originals.items():
            setattr(torch.Tensor, name, counted(method))
        yield count
    finally:
        for name, method in originals.items():
            setattr(torch.Tensor, name, method)
