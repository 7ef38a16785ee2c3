"""The jobs: one module per ``marl-edit`` command, each a typed frozen ``Config`` and
``run(cfg) -> dict`` (the summary) with ``report(summary) -> str`` (its text form).

    simulate                roll a planner out on recorded highway-env traffic
    data_build              cut recordings into cached window datasets
    pretrain_anchors        k-means anchor prototypes of real train futures
    pretrain_plausibility   train the CVAE and autoregressive plausibility models

Printing, flags and exit codes are the CLI's business (``marl_edit.cli``); a job only returns
its summary, shows tqdm bars on stderr unless told to be quiet, and raises a
:class:`~marl_edit.errors.MarlEditError` subclass naming the input at fault.
"""
