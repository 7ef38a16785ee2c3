"""Scenario search: every method that looks for the scenes a planner fails in, run on the same
bases, planners and rollout budgets.

- :mod:`~marl_edit.search.editors`: the editors (trained, uniform-random, Perturb-only) as
  functions of the editing env's observation, and their checkpoints;
- :mod:`~marl_edit.search.episodes`: the one editor episode runner;
- :mod:`~marl_edit.search.common`: the search contract (:class:`SearchResult`), the adversarial
  objective and PerturbAgent-based edits shared by the methods;
- :mod:`~marl_edit.search.bo`: Bayesian optimisation (Abeysirigoonawardena et al. 2019);
- :mod:`~marl_edit.search.advsim`: AdvSim (Wang et al. 2021), a batched cross-entropy search;
- :mod:`~marl_edit.search.strive`: STRIVE-style (Rempe et al. 2022) gradient search in the
  CVAE's latent space against a planner proxy, then a feasibility filter and the real planner.
"""
