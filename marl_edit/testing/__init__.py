"""Test support: hand-built scenes, tiny untrained models and input corruptions.

For the test suite, tools and examples only; it sits at the top of the layering (like ``jobs``)
and may import any package module, so nothing in the package may import it.

- :mod:`~marl_edit.testing.plausibility`: ``tiny`` models, ``traffic`` scenes, ``transform``.
- :mod:`~marl_edit.testing.corruption`: a ragged batch with masked entries and the corruptions
  the entry-check fuzz tests apply to it.
- :mod:`~marl_edit.testing.syncs`: ``count_host_syncs``, the tensor-to-host reads of a call.
"""
