"""Reports made from typed results: Markdown tables, figures and the CLI's summary lines
(:mod:`~marl_edit.report.stress`: the stress test's)."""
