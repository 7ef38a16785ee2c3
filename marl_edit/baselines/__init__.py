"""Prior-art scenario search, run on the same bases, planners and rollout budgets as the editor.

- :mod:`~marl_edit.baselines.common`: the search contract (:class:`SearchResult`), the
  adversarial objective and PerturbAgent-based edits shared by the methods;
- :mod:`~marl_edit.baselines.bo`: Bayesian optimisation (Abeysirigoonawardena et al. 2019);
- :mod:`~marl_edit.baselines.advsim`: AdvSim (Wang et al. 2021), a batched cross-entropy search;
- :mod:`~marl_edit.baselines.strive`: STRIVE-style (Rempe et al. 2022) gradient search in the
  CVAE's latent space against a planner proxy, then a feasibility filter and the real planner.
"""
