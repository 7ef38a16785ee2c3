"""Training, as a library under the jobs:

- :mod:`~marl_edit.training.ppo`: :class:`PPOConfig` (rsl-rl PPO), rsl-rl's train config, a
  runner without pickled saves, its prints kept off stdout;
- :mod:`~marl_edit.training.hooked_env`: :class:`HookedVecEnv`, an rsl-rl ``VecEnv`` whose
  steps are shown to hooks (per-step statistics without replacing ``env.step``);
- :mod:`~marl_edit.training.editor`: the editor's PPO (:class:`EditorTrainer`, ``marl-edit
  train``), its episode statistics, its init checkpoints;
- :mod:`~marl_edit.training.planner`: the ``ppo`` planner's rsl-rl models, highway-env training
  env, drive statistics and :class:`PlannerTrainer` (``marl-edit pretrain planner-ppo``);
- :mod:`~marl_edit.training.cotrain`: :class:`CoTrainer`, the editor and the planner in
  alternating rounds (``marl-edit cotrain``);
- :mod:`~marl_edit.training.epochs`: :func:`fit_epochs`, the resumable epoch loop of the
  window-trained models (``marl-edit pretrain forecast``, ``pretrain planner-il``);
- :mod:`~marl_edit.training.windows`: the windows those models train and are measured on
  (NGSIM train / held-out, highway-env traffic) and their encoder batches;
- :mod:`~marl_edit.training.forecast`, :mod:`~marl_edit.training.imitation`: the forecaster's
  and the IL planner's model, loss, evaluation and training;
- :mod:`~marl_edit.training.plausibility`: the plausibility models' samples, features, split,
  training and install (``marl-edit pretrain plausibility``).
"""
